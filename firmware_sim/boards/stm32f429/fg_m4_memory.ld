/* STM32F429xI (RM0090, DS9405): 2 MB flash at 0x08000000; SRAM1 112 KB + SRAM2 16 KB + SRAM3 64 KB
 * contiguous at 0x20000000 (.data, .bss); 64 KB core-coupled RAM at 0x10000000 (the stack).
 * For the 1 MB xG part set FLASH LENGTH = 1024K. */
MEMORY
{
  FLASH (rx)  : ORIGIN = 0x08000000, LENGTH = 2048K
  RAM   (rwx) : ORIGIN = 0x20000000, LENGTH = 192K
  CCM   (rw)  : ORIGIN = 0x10000000, LENGTH = 64K
}
REGION_ALIAS("STACK_RAM", CCM);
__fg_stack_size = 8192;
