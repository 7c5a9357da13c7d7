/* Default memory of an STM32F4-class part (STM32F42x: 1 MB flash, 192 KB contiguous SRAM).
 * forestgen.target.image writes its own copy of this file (same name) into the build folder,
 * first on the -L search path, when another memory size or stack size is configured. */
MEMORY
{
  FLASH (rx)  : ORIGIN = 0x08000000, LENGTH = 1024K
  RAM   (rwx) : ORIGIN = 0x20000000, LENGTH = 192K
}
REGION_ALIAS("STACK_RAM", RAM);
__fg_stack_size = 4096;
