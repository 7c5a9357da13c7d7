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

  /* .data starts with the model tables an export places in RAM (section .fg_model_ram, "--place ram"):
   * at the start of RAM, padded to a whole MPU subregion (an eighth of the next power of two >= their size,
   * at least 32 B) so that one MPU region with subregions makes exactly them read-only (fg_fault.c). */
  .data :
  {
    . = ALIGN(4);
    _sdata = .;
    __fg_ro_ram_start = .;
    KEEP(*(.fg_model_ram*))
    __fg_ro_ram_used = ABSOLUTE(. - __fg_ro_ram_start);
    __fg_ro_ram_sub = ABSOLUTE(__fg_ro_ram_used <= 256 ? 32 : __fg_ro_ram_used <= 512 ? 64 : __fg_ro_ram_used <= 1024 ? 128 :
                      __fg_ro_ram_used <= 2048 ? 256 : __fg_ro_ram_used <= 4096 ? 512 : __fg_ro_ram_used <= 8192 ? 1024 :
                      __fg_ro_ram_used <= 16384 ? 2048 : __fg_ro_ram_used <= 32768 ? 4096 :
                      __fg_ro_ram_used <= 65536 ? 8192 : __fg_ro_ram_used <= 131072 ? 16384 : 32768);
    . = __fg_ro_ram_used == 0 ? . : __fg_ro_ram_start + ALIGN(__fg_ro_ram_used, __fg_ro_ram_sub);
    __fg_ro_ram_end = .;
    *(.ramfunc)     /* code run from SRAM (fg_fit.h -DFG_FIT_IN_RAM): copied with .data */
    *(.ramfunc*)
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

  /* not zeroed, not loaded: survives a reset (the fault record of fg_fault.c) */
  .noinit (NOLOAD) :
  {
    . = ALIGN(4);
    *(.noinit)
    *(.noinit*)
    . = ALIGN(4);
  } > RAM

  /* zero-initialised data in the stack's RAM (the CCM on STM32F4: CPU only, no bus contention with SRAM):
   * fg_fit.h's work buffers with -DFG_FIT_IN_RAM; zeroed by the reset handler */
  .ccmbss (NOLOAD) :
  {
    . = ALIGN(4);
    _sccmbss = .;
    *(.ccmbss)
    *(.ccmbss*)
    . = ALIGN(4);
    _eccmbss = .;
  } > STACK_RAM

  /* the stack; its lowest 1 KB is the MPU's stack guard (fg_fault.c): aligned to it */
  .stack (NOLOAD) :
  {
    . = ALIGN(1024);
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
