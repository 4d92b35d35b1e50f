/* Memory map of QEMU's mps2-an385 (Cortex-M3): 4 MB code SRAM at 0, 4 MB data SRAM at 0x20000000.
 * The Due (SAM3X8E) has 512 KB flash at 0x80000 and 96 KB SRAM: the sizes printed by `make m3`
 * are what matters for it, this layout only has to run under QEMU. */
MEMORY
{
    FLASH (rx) : ORIGIN = 0x00000000, LENGTH = 4M
    RAM (rwx)  : ORIGIN = 0x20000000, LENGTH = 4M
}

ENTRY(reset_handler)
_stack_top = ORIGIN(RAM) + LENGTH(RAM);

SECTIONS
{
    .text : {
        KEEP(*(.vectors))
        *(.text*)
        *(.rodata*)
        . = ALIGN(4);
    } > FLASH

    /* ARM exception-index tables of libgcc */
    .ARM.exidx : { *(.ARM.exidx*) } > FLASH

    _data_load = LOADADDR(.data);
    .data : {
        _data_start = .;
        *(.ramfunc*)   /* the control step's code with make M3_RAMFUNC=1, as the Due's core places it */
        *(.data*)
        . = ALIGN(4);
        _data_end = .;
    } > RAM AT > FLASH

    .bss (NOLOAD) : {
        _bss_start = .;
        *(.bss*)
        *(COMMON)
        . = ALIGN(4);
        _bss_end = .;
    } > RAM
    end = .;
}
