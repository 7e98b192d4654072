# Phoenix board for the MicroPython qemu port (BOARD_DIR=): the RAM and VM of an STM32H743
# (Cortex-M7 @480 MHz, NUCLEO_H743ZI) on QEMU's MPS2 AN500 (Cortex-M7).  docs/performance.md §9.
#
# Heap: the stm32 port's stm32h743.ld puts the 16 KiB stack at the top of the 512 KiB AXI SRAM
# and gives the GC heap the rest after .data + .bss (~16 KiB without networking):
# 512 - 16 - 16 = 480 KiB.
QEMU_ARCH = arm
QEMU_MACHINE = mps2-an500

CFLAGS += -mthumb -mcpu=cortex-m7 -mfloat-abi=hard -mfpu=fpv5-d16
CFLAGS += -DQEMU_SOC_MPS2
CFLAGS += -DMICROPY_HW_MCU_NAME='"Cortex-M7 (STM32H743-like)"'
CFLAGS += -DMICROPY_OPT_COMPUTED_GOTO=1

MICROPY_HEAP_SIZE ?= 491520
MICROPY_STACK_SIZE = 16384
# NUCLEO_H743ZI builds with double-precision floats (its mpconfigboard.mk), as does AN500.
MICROPY_FLOAT_IMPL = double
SUPPORTS_HARDWARE_FP_DOUBLE = 1

MICROPY_HW_ROMFS_PART0_START = 0x60C00000
MICROPY_HW_ROMFS_PART0_SIZE = 0x00400000

LDSCRIPT = mcu/arm/mps2.ld
SRC_BOARD_O = shared/runtime/gchelper_native.o shared/runtime/gchelper_thumb2.o
MPY_CROSS_FLAGS += -march=armv7emdp
