/* Arm MPS2 + AN386 (Cortex-M4; qemu -M mps2-an386): code in ZBT SSRAM1 (4 MB at 0x00000000, where
 * the core fetches its vector table at reset), data in ZBT SSRAM2/3 (4 MB at 0x20000000). */
MEMORY
{
  FLASH (rx)  : ORIGIN = 0x00000000, LENGTH = 4096K
  RAM   (rwx) : ORIGIN = 0x20000000, LENGTH = 4096K
}
REGION_ALIAS("STACK_RAM", RAM);
__fg_stack_size = 8192;
