/* STM32F405xG (RM0090, DS8626): 1 MB flash at 0x08000000; SRAM1 112 KB + SRAM2 16 KB
 * contiguous at 0x20000000 (DMA-capable: .data, .bss); 64 KB core-coupled RAM at 0x10000000 (CPU
 * only, zero wait state, no DMA: the stack). */
MEMORY
{
  FLASH (rx)  : ORIGIN = 0x08000000, LENGTH = 1024K
  RAM   (rwx) : ORIGIN = 0x20000000, LENGTH = 128K
  CCM   (rw)  : ORIGIN = 0x10000000, LENGTH = 64K
}
REGION_ALIAS("STACK_RAM", CCM);
__fg_stack_size = 8192;
