# Phoenix board for the MicroPython qemu port (BOARD_DIR=): the RAM and VM of a PYBv1.1
# (STM32F405RG, Cortex-M4F @168 MHz) on QEMU's MPS2 AN386 (Cortex-M4).  docs/performance.md §9.
#
# Heap: the stm32 port's stm32f405.ld puts the 16 KiB stack at the top of the 128 KiB
# SRAM1+SRAM2 and gives the GC heap everything between the end of .bss and the stack:
# 128 - 16 - (.data + .bss of a PYBV11 build, ~15 KiB) = 97 KiB.  (The 64 KiB CCM RAM holds the
# internal-flash filesystem cache on a PYBv1.1, not heap.)  mcu-bench also builds this board
# with a 3 MiB heap (MICROPY_HEAP_SIZE on the command line) for the timing runs, whose stub
# stack and per-tick sample arrays would not fit in 97 KiB; the VM is the same.
QEMU_ARCH = arm
QEMU_MACHINE = mps2-an386

CFLAGS += -mthumb -mcpu=cortex-m4 -mfloat-abi=hard -mfpu=fpv4-sp-d16
CFLAGS += -DQEMU_SOC_MPS2
CFLAGS += -DMICROPY_HW_MCU_NAME='"Cortex-M4F (PYBv1.1-like)"'
# VM options of ports/stm32/mpconfigport.h that change speed and that the qemu port leaves at
# the py/mpconfig.h default: the bytecode dispatcher through a jump table.
CFLAGS += -DMICROPY_OPT_COMPUTED_GOTO=1

MICROPY_HEAP_SIZE ?= 99328
MICROPY_STACK_SIZE = 16384
# Double-precision floats, as the PYBV11 "DP" variant (boards/PYBV11/mpconfigvariant_DP.mk):
# gait.build() (background, not the tick) computes the gait nodes in floats, and with the
# default single precision a PYBv1.1 builds different splines than the host (the session's
# digest differs from CPython's: docs/performance.md §9).  The M4F's FPU is single precision,
# so doubles are software floats here, which costs background time only.
MICROPY_FLOAT_IMPL = double
SUPPORTS_HARDWARE_FP_SINGLE = 1

# AN386 has the AN385 memory map: 16 MiB PSRAM at 0x21000000 holds the ROMFS image.
MICROPY_HW_ROMFS_PART0_START = 0x21000000
MICROPY_HW_ROMFS_PART0_SIZE = 0x00400000

LDSCRIPT = mcu/arm/mps2.ld
SRC_BOARD_O = shared/runtime/gchelper_native.o shared/runtime/gchelper_thumb2.o
MPY_CROSS_FLAGS += -march=armv7emsp
