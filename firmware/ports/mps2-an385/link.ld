/* Memory of the crawler firmware on QEMU's mps2-an385 (Cortex-M3): the board has 4 MiB of code
 * SRAM at 0 and 4 MiB of data SRAM at 0x20000000, but the image is held to the project's budget
 * of 32 KiB flash and 8 KiB RAM, so it fits almost any microcontroller: the link fails beyond. */
MEMORY
{
    FLASH (rx)  : ORIGIN = 0x00000000, LENGTH = 32K
    RAM   (rwx) : ORIGIN = 0x20000000, LENGTH = 8K
}

STACK_SIZE = 2048;
ENTRY(Reset_Handler)

SECTIONS
{
    .text :
    {
        KEEP(*(.vectors))
        *(.text*)
        *(.rodata*)
        . = ALIGN(4);
    } > FLASH

    .ARM.exidx : { *(.ARM.exidx*) } > FLASH

    _data_load = LOADADDR(.data);
    .data :
    {
        _data_start = .;
        *(.data*)
        . = ALIGN(4);
        _data_end = .;
    } > RAM AT > FLASH

    .bss (NOLOAD) :
    {
        _bss_start = .;
        *(.bss*)
        *(COMMON)
        . = ALIGN(4);
        _bss_end = .;
    } > RAM

    .stack (NOLOAD) :
    {
        . = ALIGN(8);
        . = . + STACK_SIZE;
        _stack_top = .;
    } > RAM

    ASSERT(_stack_top <= ORIGIN(RAM) + LENGTH(RAM), "RAM budget (8 KiB) exceeded")
}
