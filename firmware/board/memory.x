/* STM32F446RE (RM0390, datasheet DS10693 memory map). K = KiB. */
MEMORY
{
  /* 512 KiB of main flash, sectors 0..=7. */
  FLASH : ORIGIN = 0x08000000, LENGTH = 512K
  /* 128 KiB of contiguous SRAM: SRAM1 (112 KiB) followed by SRAM2 (16 KiB). */
  RAM : ORIGIN = 0x20000000, LENGTH = 128K
}
