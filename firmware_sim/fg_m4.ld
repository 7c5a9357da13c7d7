/* Linker script of the forestgen Cortex-M4 images (firmware_sim and measurement images).
 * Flash = .isr_vector + .text + .rodata + .data (load image); RAM = .data + .bss + .stack.
 * The memory comes from the first fg_m4_memory.ld on the -L path: firmware_sim/ (default,
 * STM32F4-class 1 MB / 192 KB), firmware_sim/boards/BOARD/ (per board), or the one
 * forestgen.target.image writes. It defines the regions FLASH, RAM and STACK_RAM (an alias of
 * RAM, or the core-coupled RAM on STM32F4 boards) and __fg_stack_size. */
INCLUDE fg_m4_memory.ld

ENTRY(Reset_Handler)

SECTIONS
{
  .isr_vector :
  {
    . = ALIGN(4);
    KEEP(*(.isr_vector))
    . = ALIGN(4);
  } > FLASH

  .text :
  {
    . = ALIGN(4);
    *(.text)
    *(.text*)
    *(.glue_7)
    *(.glue_7t)
    . = ALIGN(4);
  } > FLASH

  .rodata :
  {
    . = ALIGN(4);
    *(.rodata)
    *(.rodata*)
    . = ALIGN(4);
  } > FLASH

  .ARM.exidx :
  {
    *(.ARM.exidx* .gnu.linkonce.armexidx.*)
  } > FLASH

  _sidata = LOADADDR(.data);

  .data :
  {
    . = ALIGN(4);
    _sdata = .;
    *(.data)
    *(.data*)
    . = ALIGN(4);
    _edata = .;
  } > RAM AT > FLASH

  .bss (NOLOAD) :
  {
    . = ALIGN(4);
    _sbss = .;
    *(.bss)
    *(.bss*)
    *(COMMON)
    . = ALIGN(4);
    _ebss = .;
  } > RAM

  .stack (NOLOAD) :
  {
    . = ALIGN(8);
    _sstack = .;
    . = . + __fg_stack_size;
    . = ALIGN(8);
    _estack = .;
  } > STACK_RAM

  /DISCARD/ :
  {
    *(.ARM.attributes)
    *(.comment)
  }
}
