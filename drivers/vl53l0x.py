"""The ST VL53L0X time-of-flight ranging sensor, register by register, over I2C: the I2C
interface after the datasheet (DS11555), the ranging registers, init sequence, tuning and
timing-budget arithmetic after ST's API (STSW-IMG005; user manual UM2039). Each method's
docstring names the API function it follows."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Protocol

from tendril import ranging

DEFAULT_ADDRESS = 0x29
"""7-bit address of every VL53L0X at power-up (and after XSHUT)."""
MODEL_ID = 0xEE
"""What IDENTIFICATION_MODEL_ID reads on a VL53L0X."""

# Registers, named as in the API's vl53l0x_device.h (page 0 unless noted).
SYSRANGE_START = 0x00
SYSTEM_SEQUENCE_CONFIG = 0x01
SYSTEM_INTERRUPT_CONFIG_GPIO = 0x0A
SYSTEM_INTERRUPT_CLEAR = 0x0B
RESULT_INTERRUPT_STATUS = 0x13
RESULT_RANGE_STATUS = 0x14
FINAL_RANGE_CONFIG_MIN_COUNT_RATE_RTN_LIMIT = 0x44
MSRC_CONFIG_TIMEOUT_MACROP = 0x46
DYNAMIC_SPAD_NUM_REQUESTED_REF_SPAD = 0x4E
"""Page 1."""
DYNAMIC_SPAD_REF_EN_START_OFFSET = 0x4F
"""Page 1."""
PRE_RANGE_CONFIG_VCSEL_PERIOD = 0x50
PRE_RANGE_CONFIG_TIMEOUT_MACROP_HI = 0x51
MSRC_CONFIG_CONTROL = 0x60
FINAL_RANGE_CONFIG_VCSEL_PERIOD = 0x70
FINAL_RANGE_CONFIG_TIMEOUT_MACROP_HI = 0x71
POWER_MANAGEMENT_GO1_POWER_FORCE = 0x80
GPIO_HV_MUX_ACTIVE_HIGH = 0x84
VHV_CONFIG_PAD_SCL_SDA__EXTSUP_HV = 0x89
I2C_SLAVE_DEVICE_ADDRESS = 0x8A
GLOBAL_CONFIG_SPAD_ENABLES_REF_0 = 0xB0
"""The first of the six bytes of the reference SPAD enables (0xB0-0xB5)."""
GLOBAL_CONFIG_REF_EN_START_SELECT = 0xB6
IDENTIFICATION_MODEL_ID = 0xC0

# Registers the API writes by number only.
PAGE_SELECT = 0xFF
"""Selects the register page of the accesses that follow: 0 normal, 1, 6 and 7 internal."""
I2C_MODE = 0x88
"""0x00 sets I2C standard mode (VL53L0X_DataInit)."""
INTERNAL_START = 0x00
"""Page 1: written 0 before and 1 after the page-1 accesses of init and start."""
STOP_VARIABLE = 0x91
"""Page 1: read at init, written back at every start (the API's StopVariable)."""
NVM_READ_ENABLE = 0x81
"""Page 7: 1 while the NVM is read (VL53L0X_get_info_from_device)."""
NVM_STROBE = 0x83
"""Pages 6-7: starts an NVM word read when written 0; nonzero once the word is in."""
NVM_ADDRESS = 0x94
"""Page 7: the NVM word to read; word 0x6B holds the reference SPAD count and type."""
NVM_DATA_SPAD_INFO = 0x92
"""Page 7: bits 6:0 reference SPAD count, bit 7 set when they are aperture SPADs."""

SPAD_INFO_NVM_WORD = 0x6B
SYSRANGE_MODE_SINGLESHOT = 0x01
"""SYSRANGE_START: start one measurement, or stop continuous ranging."""
SYSRANGE_MODE_BACKTOBACK = 0x02
"""SYSRANGE_START: continuous ranging, each measurement right after the last."""
VHV_CALIBRATION_START = 0x40
"""Or-ed into SYSRANGE_START for the VHV reference calibration."""
INTERRUPT_NEW_SAMPLE_READY = 0x04
"""SYSTEM_INTERRUPT_CONFIG_GPIO: interrupt on each new measurement."""
INTERRUPT_STATUS_MASK = 0x07
"""RESULT_INTERRUPT_STATUS bits 2:0: nonzero when a measurement is ready."""
SEQUENCE_ALL_BUT_MSRC_TCC = 0xE8
"""SYSTEM_SEQUENCE_CONFIG after init: DSS, pre-range and final range (no MSRC or TCC)."""
SEQUENCE_VHV_CALIBRATION = 0x01
SEQUENCE_PHASE_CALIBRATION = 0x02
RESULT_BLOCK_BYTES = 12
"""RESULT_RANGE_STATUS onwards as VL53L0X_GetRangingMeasurementData reads it: byte 0 the
device range status (bits 6:3), bytes 10-11 the range in mm."""
REF_SPADS_REQUESTED = 0x2C
REF_SPAD_BYTES = 6
FIRST_APERTURE_SPAD = 12
SIGNAL_RATE_LIMIT_MCPS = 0.25
"""Final range return signal rate limit the API sets at init (Q9.7 in the register)."""

DEFAULT_TUNING_SETTINGS: tuple[tuple[int, int], ...] = (
    (0xFF, 0x01), (0x00, 0x00),
    (0xFF, 0x00), (0x09, 0x00), (0x10, 0x00), (0x11, 0x00), (0x24, 0x01), (0x25, 0xFF),
    (0x75, 0x00),
    (0xFF, 0x01), (0x4E, 0x2C), (0x48, 0x00), (0x30, 0x20),
    (0xFF, 0x00), (0x30, 0x09), (0x54, 0x00), (0x31, 0x04), (0x32, 0x03), (0x40, 0x83),
    (0x46, 0x25), (0x60, 0x00), (0x27, 0x00), (0x50, 0x06), (0x51, 0x00), (0x52, 0x96),
    (0x56, 0x08), (0x57, 0x30), (0x61, 0x00), (0x62, 0x00), (0x64, 0x00), (0x65, 0x00),
    (0x66, 0xA0),
    (0xFF, 0x01), (0x22, 0x32), (0x47, 0x14), (0x49, 0xFF), (0x4A, 0x00),
    (0xFF, 0x00), (0x7A, 0x0A), (0x7B, 0x00), (0x78, 0x21),
    (0xFF, 0x01), (0x23, 0x34), (0x42, 0x00), (0x44, 0xFF), (0x45, 0x26), (0x46, 0x05),
    (0x40, 0x40), (0x0E, 0x06), (0x20, 0x1A), (0x43, 0x40),
    (0xFF, 0x00), (0x34, 0x03), (0x35, 0x44),
    (0xFF, 0x01), (0x31, 0x04), (0x4B, 0x09), (0x4C, 0x05), (0x4D, 0x04),
    (0xFF, 0x00), (0x44, 0x00), (0x45, 0x20), (0x47, 0x08), (0x48, 0x28), (0x67, 0x00),
    (0x70, 0x04), (0x71, 0x01), (0x72, 0xFE), (0x76, 0x00), (0x77, 0x00),
    (0xFF, 0x01), (0x0D, 0x01),
    (0xFF, 0x00), (0x80, 0x01), (0x01, 0xF8),
    (0xFF, 0x01), (0x8E, 0x01), (0x00, 0x01), (0xFF, 0x00), (0x80, 0x00),
)
"""(register, value) writes of DefaultTuningSettings (vl53l0x_tuning.h), applied by
VL53L0X_load_tuning_settings; the 0xFF writes select the page."""

# Timing budget (VL53L0X_get/set_measurement_timing_budget_micro_seconds), in us.
MIN_TIMING_BUDGET_US = 20_000
START_OVERHEAD_GET_US = 1910
START_OVERHEAD_SET_US = 1320
"""The API uses a different start overhead when it sets the budget than when it reads it."""
END_OVERHEAD_US = 960
MSRC_OVERHEAD_US = 660
TCC_OVERHEAD_US = 590
DSS_OVERHEAD_US = 690
PRE_RANGE_OVERHEAD_US = 660
FINAL_RANGE_OVERHEAD_US = 550
PLL_PERIOD_PS = 1655
MACRO_PERIOD_VCLKS = 2304

POLL_S = 0.001
"""Pause between two polls of a status register."""


class SMBusLike(Protocol):
    """The part of smbus2.SMBus the driver uses: read_byte_data, write_byte_data,
    read_i2c_block_data and write_i2c_block_data (7-bit addresses); tests pass an emulator
    of the device at that boundary."""

    def read_byte_data(self, i2c_addr: int, register: int) -> int: ...
    def write_byte_data(self, i2c_addr: int, register: int, value: int) -> None: ...
    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int) -> list[int]: ...
    def write_i2c_block_data(self, i2c_addr: int, register: int, data: Sequence[int]) -> None: ...


class VL53L0XError(RuntimeError):
    """A sensor that failed; the message names the sensor and its address."""


class SensorIOError(VL53L0XError):
    """An I2C transfer to the sensor failed (no acknowledge, bus error)."""


class SensorTimeout(VL53L0XError):
    """The sensor did not finish what it was asked within the time allowed."""


@dataclass(frozen=True)
class Measurement:
    """One ranging result: the range register and the device range status."""

    range_mm: int
    device_status: int
    """`(RESULT_RANGE_STATUS & 0x78) >> 3`, 11 for a valid range."""

    @property
    def range_status(self) -> int:
        """The API's RangeStatus (0 valid), `tendril.ranging.range_status`."""
        return ranging.range_status(self.device_status)


@dataclass(frozen=True)
class SequenceSteps:
    """Which steps a measurement runs (SYSTEM_SEQUENCE_CONFIG, VL53L0X_GetSequenceStepEnables)."""

    tcc: bool
    dss: bool
    msrc: bool
    pre_range: bool
    final_range: bool

    @classmethod
    def of(cls, config: int) -> SequenceSteps:
        return cls(tcc=bool(config & 0x10), dss=bool(config & 0x08), msrc=bool(config & 0x04),
                   pre_range=bool(config & 0x40), final_range=bool(config & 0x80))


@dataclass(frozen=True)
class StepTimeouts:
    """The steps' timeouts as get_sequence_step_timeout computes them."""

    pre_range_vcsel_pclks: int
    final_range_vcsel_pclks: int
    msrc_dss_tcc_us: int
    pre_range_mclks: int
    pre_range_us: int
    final_range_us: int


def decode_vcsel_period(value: int) -> int:
    """VCSEL pulse period in PCLKs of its register value (VL53L0X_decode_vcsel_period)."""
    return (value + 1) << 1


def macro_period_ns(vcsel_pclks: int) -> int:
    """Macro period in ns for a VCSEL period (VL53L0X_calc_macro_period_ps, rounded)."""
    return (MACRO_PERIOD_VCLKS * vcsel_pclks * PLL_PERIOD_PS + 500) // 1000


def timeout_mclks_to_us(mclks: int, vcsel_pclks: int) -> int:
    """VL53L0X_calc_timeout_us."""
    period_ns = macro_period_ns(vcsel_pclks)
    return (mclks * period_ns + period_ns // 2) // 1000


def timeout_us_to_mclks(us: int, vcsel_pclks: int) -> int:
    """VL53L0X_calc_timeout_mclks."""
    period_ns = macro_period_ns(vcsel_pclks)
    return (us * 1000 + period_ns // 2) // period_ns


def decode_timeout(value: int) -> int:
    """Timeout in MCLKs of its 16-bit register value, LSByte * 2^MSByte + 1
    (VL53L0X_decode_timeout)."""
    return ((value & 0xFF) << (value >> 8)) + 1


def encode_timeout(mclks: int) -> int:
    """The 16-bit register value of a timeout in MCLKs (VL53L0X_encode_timeout)."""
    if mclks <= 0:
        return 0
    lsb, msb = mclks - 1, 0
    while lsb > 0xFF:
        lsb >>= 1
        msb += 1
    return (msb << 8) | lsb


def reference_spad_map(nvm_map: Sequence[int], count: int, aperture: bool) -> list[int]:
    """The reference SPAD enables to write: the first `count` good SPADs of `nvm_map`
    from the first aperture SPAD on (aperture) or from SPAD 0 (VL53L0X_set_reference_spads,
    assuming the NVM values are valid)."""
    first = FIRST_APERTURE_SPAD if aperture else 0
    spads = [i for i in range(8 * len(nvm_map)) if nvm_map[i // 8] >> (i % 8) & 1]
    enabled = [i for i in spads if i >= first][:count]
    out = [0] * len(nvm_map)
    for i in enabled:
        out[i // 8] |= 1 << (i % 8)
    return out


class VL53L0X:
    """One sensor at `address` on `bus`; `name` (e.g. "sensor 1") labels its errors.

    The datasheet (DS11555) documents the I2C interface (7-bit address 0x29 at power-up,
    register index then data, multi-byte values big-endian, auto-increment) but not the
    ranging registers: those, the init sequence, the tuning settings, the timing-budget
    arithmetic and the reference SPAD setup come from ST's API (STSW-IMG005: vl53l0x_api.c,
    vl53l0x_api_core.c, vl53l0x_tuning.h; user manual UM2039), with the register names of
    vl53l0x_device.h as Pololu's vl53l0x-arduino library lists them."""

    def __init__(self, bus: SMBusLike, address: int = DEFAULT_ADDRESS, name: str = "VL53L0X",
                 io_timeout_s: float = 0.5) -> None:
        self.bus = bus
        self.address = address
        self.name = name
        self.io_timeout_s = io_timeout_s
        """Limit of each wait during init (SPAD info, reference calibrations)."""
        self.stop_variable = 0

    def __str__(self) -> str:
        return f"{self.name} (VL53L0X at 0x{self.address:02X})"

    # -- register access -------------------------------------------------------------

    def _io(self, what: str, transfer: Callable[[], object]) -> object:
        try:
            return transfer()
        except OSError as e:
            raise SensorIOError(f"{self}: I2C {what} failed: {e}") from e

    def read_u8(self, reg: int) -> int:
        return self._io(f"read of register 0x{reg:02X}",
                        lambda: self.bus.read_byte_data(self.address, reg))

    def write_u8(self, reg: int, value: int) -> None:
        self._io(f"write of register 0x{reg:02X}",
                 lambda: self.bus.write_byte_data(self.address, reg, value & 0xFF))

    def read_block(self, reg: int, length: int) -> list[int]:
        return list(self._io(f"read of {length} bytes at 0x{reg:02X}",
                             lambda: self.bus.read_i2c_block_data(self.address, reg, length)))

    def write_block(self, reg: int, data: Sequence[int]) -> None:
        self._io(f"write of {len(data)} bytes at 0x{reg:02X}",
                 lambda: self.bus.write_i2c_block_data(self.address, reg, list(data)))

    def read_u16(self, reg: int) -> int:
        high, low = self.read_block(reg, 2)
        return high << 8 | low

    def write_u16(self, reg: int, value: int) -> None:
        self.write_block(reg, [(value >> 8) & 0xFF, value & 0xFF])

    def write_sequence(self, writes: Sequence[tuple[int, int]]) -> None:
        for reg, value in writes:
            self.write_u8(reg, value)

    @contextmanager
    def _page1(self, power_force: bool = True) -> Iterator[None]:
        """The page-1 access the API wraps around StopVariable."""
        if power_force:
            self.write_u8(POWER_MANAGEMENT_GO1_POWER_FORCE, 0x01)
        self.write_sequence([(PAGE_SELECT, 0x01), (INTERNAL_START, 0x00)])
        yield
        self.write_sequence([(INTERNAL_START, 0x01), (PAGE_SELECT, 0x00)])
        if power_force:
            self.write_u8(POWER_MANAGEMENT_GO1_POWER_FORCE, 0x00)

    def _wait(self, ready: Callable[[], bool], timeout_s: float, what: str) -> None:
        """Poll `ready` until true; `SensorTimeout` naming `what` once `timeout_s` has
        passed (checked once more after the deadline, so a paused process is no timeout)."""
        deadline = time.monotonic() + timeout_s
        while not ready():
            if time.monotonic() > deadline:
                raise SensorTimeout(f"{self}: {what} did not come within {timeout_s:g} s")
            time.sleep(POLL_S)

    # -- identity and address ----------------------------------------------------------

    def model_id(self) -> int:
        return self.read_u8(IDENTIFICATION_MODEL_ID)

    def set_address(self, address: int) -> None:
        """Move the sensor to 7-bit `address` (VL53L0X_SetDeviceAddress); it keeps it until
        power-down or XSHUT."""
        self.write_u8(I2C_SLAVE_DEVICE_ADDRESS, address & 0x7F)
        self.address = address

    # -- init ------------------------------------------------------------------------

    def init(self, timing_budget_s: float, io_2v8: bool = True) -> None:
        """VL53L0X_DataInit, VL53L0X_StaticInit and VL53L0X_PerformRefCalibration, with
        the measurement timing budget `timing_budget_s` (UM2039, the API's init sequence).
        `io_2v8` switches the I/O to 2.8 V, as on the usual breakout boards. Like Pololu's
        library, it assumes the reference SPAD map ST stores in each module's NVM is valid
        and does not run VL53L0X_PerformRefSpadManagement (UM2039: done by ST on bare
        modules; redo it only under a cover glass)."""
        found = self.model_id()
        if found != MODEL_ID:
            raise VL53L0XError(f"{self}: model id 0x{found:02X}, not 0x{MODEL_ID:02X}: "
                               "is this a VL53L0X?")
        self._data_init(io_2v8)
        self._static_init(timing_budget_s)
        self._reference_calibration()

    def _data_init(self, io_2v8: bool) -> None:
        """VL53L0X_DataInit."""
        if io_2v8:
            self.write_u8(VHV_CONFIG_PAD_SCL_SDA__EXTSUP_HV,
                          self.read_u8(VHV_CONFIG_PAD_SCL_SDA__EXTSUP_HV) | 0x01)
        self.write_u8(I2C_MODE, 0x00)
        with self._page1():
            self.stop_variable = self.read_u8(STOP_VARIABLE)
        # disable the SIGNAL_RATE_MSRC (bit 1) and SIGNAL_RATE_PRE_RANGE (bit 4) limit checks
        self.write_u8(MSRC_CONFIG_CONTROL, self.read_u8(MSRC_CONFIG_CONTROL) | 0x12)
        self.write_u16(FINAL_RANGE_CONFIG_MIN_COUNT_RATE_RTN_LIMIT,
                       round(SIGNAL_RATE_LIMIT_MCPS * (1 << 7)))
        self.write_u8(SYSTEM_SEQUENCE_CONFIG, 0xFF)

    def _static_init(self, timing_budget_s: float) -> None:
        """VL53L0X_StaticInit: reference SPADs, tuning settings, interrupt, sequence, budget."""
        count, aperture = self.spad_info()
        nvm_map = self.read_block(GLOBAL_CONFIG_SPAD_ENABLES_REF_0, REF_SPAD_BYTES)
        self.write_sequence([(PAGE_SELECT, 0x01), (DYNAMIC_SPAD_REF_EN_START_OFFSET, 0x00),
                             (DYNAMIC_SPAD_NUM_REQUESTED_REF_SPAD, REF_SPADS_REQUESTED),
                             (PAGE_SELECT, 0x00), (GLOBAL_CONFIG_REF_EN_START_SELECT, 0xB4)])
        self.write_block(GLOBAL_CONFIG_SPAD_ENABLES_REF_0,
                         reference_spad_map(nvm_map, count, aperture))
        self.write_sequence(DEFAULT_TUNING_SETTINGS)
        # VL53L0X_SetGpioConfig: interrupt on a new sample, active low
        self.write_u8(SYSTEM_INTERRUPT_CONFIG_GPIO, INTERRUPT_NEW_SAMPLE_READY)
        self.write_u8(GPIO_HV_MUX_ACTIVE_HIGH, self.read_u8(GPIO_HV_MUX_ACTIVE_HIGH) & ~0x10)
        self.write_u8(SYSTEM_INTERRUPT_CLEAR, 0x01)
        self.write_u8(SYSTEM_SEQUENCE_CONFIG, SEQUENCE_ALL_BUT_MSRC_TCC)
        self.set_timing_budget(timing_budget_s)

    def spad_info(self) -> tuple[int, bool]:
        """(reference SPAD count, whether they are aperture SPADs) from the NVM
        (VL53L0X_get_info_from_device, the reference SPAD part)."""
        self.write_sequence([(POWER_MANAGEMENT_GO1_POWER_FORCE, 0x01), (PAGE_SELECT, 0x01),
                             (INTERNAL_START, 0x00), (PAGE_SELECT, 0x06)])
        self.write_u8(NVM_STROBE, self.read_u8(NVM_STROBE) | 0x04)
        self.write_sequence([(PAGE_SELECT, 0x07), (NVM_READ_ENABLE, 0x01),
                             (POWER_MANAGEMENT_GO1_POWER_FORCE, 0x01),
                             (NVM_ADDRESS, SPAD_INFO_NVM_WORD), (NVM_STROBE, 0x00)])
        self._wait(lambda: self.read_u8(NVM_STROBE) != 0, self.io_timeout_s,
                   "the reference SPAD info")
        self.write_u8(NVM_STROBE, 0x01)
        info = self.read_u8(NVM_DATA_SPAD_INFO)
        self.write_sequence([(NVM_READ_ENABLE, 0x00), (PAGE_SELECT, 0x06)])
        self.write_u8(NVM_STROBE, self.read_u8(NVM_STROBE) & ~0x04)
        self.write_sequence([(PAGE_SELECT, 0x01), (INTERNAL_START, 0x01), (PAGE_SELECT, 0x00),
                             (POWER_MANAGEMENT_GO1_POWER_FORCE, 0x00)])
        return info & 0x7F, bool(info & 0x80)

    def _reference_calibration(self) -> None:
        """VL53L0X_perform_ref_calibration: the VHV then the phase calibration."""
        self.write_u8(SYSTEM_SEQUENCE_CONFIG, SEQUENCE_VHV_CALIBRATION)
        self._single_reference_calibration(VHV_CALIBRATION_START, "the VHV calibration")
        self.write_u8(SYSTEM_SEQUENCE_CONFIG, SEQUENCE_PHASE_CALIBRATION)
        self._single_reference_calibration(0x00, "the phase calibration")
        self.write_u8(SYSTEM_SEQUENCE_CONFIG, SEQUENCE_ALL_BUT_MSRC_TCC)

    def _single_reference_calibration(self, start_bits: int, what: str) -> None:
        """VL53L0X_perform_single_ref_calibration."""
        self.write_u8(SYSRANGE_START, SYSRANGE_MODE_SINGLESHOT | start_bits)
        self._wait(self.data_ready, self.io_timeout_s, what)
        self.write_u8(SYSTEM_INTERRUPT_CLEAR, 0x01)
        self.write_u8(SYSRANGE_START, 0x00)

    # -- timing budget -----------------------------------------------------------------

    def sequence_steps(self) -> SequenceSteps:
        return SequenceSteps.of(self.read_u8(SYSTEM_SEQUENCE_CONFIG))

    def step_timeouts(self, steps: SequenceSteps) -> StepTimeouts:
        """get_sequence_step_timeout for every step (final range net of the pre-range)."""
        pre_pclks = decode_vcsel_period(self.read_u8(PRE_RANGE_CONFIG_VCSEL_PERIOD))
        final_pclks = decode_vcsel_period(self.read_u8(FINAL_RANGE_CONFIG_VCSEL_PERIOD))
        msrc_mclks = self.read_u8(MSRC_CONFIG_TIMEOUT_MACROP) + 1
        pre_mclks = decode_timeout(self.read_u16(PRE_RANGE_CONFIG_TIMEOUT_MACROP_HI))
        final_mclks = decode_timeout(self.read_u16(FINAL_RANGE_CONFIG_TIMEOUT_MACROP_HI))
        if steps.pre_range:
            final_mclks -= pre_mclks
        return StepTimeouts(
            pre_range_vcsel_pclks=pre_pclks, final_range_vcsel_pclks=final_pclks,
            msrc_dss_tcc_us=timeout_mclks_to_us(msrc_mclks, pre_pclks),
            pre_range_mclks=pre_mclks, pre_range_us=timeout_mclks_to_us(pre_mclks, pre_pclks),
            final_range_us=timeout_mclks_to_us(final_mclks, final_pclks))

    @staticmethod
    def _steps_us(steps: SequenceSteps, t: StepTimeouts) -> int:
        """Time of the steps before the final range, with their overheads."""
        used_us = 0
        if steps.tcc:
            used_us += t.msrc_dss_tcc_us + TCC_OVERHEAD_US
        if steps.dss:
            used_us += 2 * (t.msrc_dss_tcc_us + DSS_OVERHEAD_US)
        elif steps.msrc:
            used_us += t.msrc_dss_tcc_us + MSRC_OVERHEAD_US
        if steps.pre_range:
            used_us += t.pre_range_us + PRE_RANGE_OVERHEAD_US
        return used_us

    def timing_budget_s(self) -> float:
        """The measurement timing budget the registers give
        (VL53L0X_get_measurement_timing_budget_micro_seconds)."""
        steps = self.sequence_steps()
        t = self.step_timeouts(steps)
        budget_us = START_OVERHEAD_GET_US + END_OVERHEAD_US + self._steps_us(steps, t)
        if steps.final_range:
            budget_us += t.final_range_us + FINAL_RANGE_OVERHEAD_US
        return budget_us / 1e6

    def set_timing_budget(self, budget_s: float) -> None:
        """Give the final range what the budget leaves after the other steps
        (VL53L0X_set_measurement_timing_budget_micro_seconds)."""
        budget_us = round(budget_s * 1e6)
        if budget_us < MIN_TIMING_BUDGET_US:
            raise ValueError(f"{self}: timing budget {budget_s:g} s is below the minimum "
                             f"{MIN_TIMING_BUDGET_US / 1e6:g} s")
        steps = self.sequence_steps()
        if not steps.final_range:
            return
        t = self.step_timeouts(steps)
        used_us = (START_OVERHEAD_SET_US + END_OVERHEAD_US + self._steps_us(steps, t)
                   + FINAL_RANGE_OVERHEAD_US)
        if used_us > budget_us:
            raise ValueError(f"{self}: timing budget {budget_s:g} s is shorter than the "
                             f"{used_us / 1e6:g} s its ranging steps need")
        final_mclks = timeout_us_to_mclks(budget_us - used_us, t.final_range_vcsel_pclks)
        if steps.pre_range:
            final_mclks += t.pre_range_mclks
        self.write_u16(FINAL_RANGE_CONFIG_TIMEOUT_MACROP_HI, encode_timeout(final_mclks))

    # -- ranging ---------------------------------------------------------------------

    def start_continuous(self) -> None:
        """Back-to-back continuous ranging (VL53L0X_StartMeasurement)."""
        with self._page1():
            self.write_u8(STOP_VARIABLE, self.stop_variable)
        self.write_u8(SYSRANGE_START, SYSRANGE_MODE_BACKTOBACK)

    def stop_continuous(self) -> None:
        """VL53L0X_StopMeasurement."""
        self.write_u8(SYSRANGE_START, SYSRANGE_MODE_SINGLESHOT)
        with self._page1(power_force=False):
            self.write_u8(STOP_VARIABLE, 0x00)

    def data_ready(self) -> bool:
        """Whether a measurement waits (VL53L0X_GetMeasurementDataReady, interrupt mode)."""
        return bool(self.read_u8(RESULT_INTERRUPT_STATUS) & INTERRUPT_STATUS_MASK)

    def read(self, timeout_s: float) -> Measurement:
        """The next measurement, once the interrupt status says it is ready, and clear it
        (VL53L0X_GetRangingMeasurementData, VL53L0X_ClearInterruptMask); `SensorTimeout`
        after `timeout_s`."""
        self._wait(self.data_ready, timeout_s, "a measurement")
        block = self.read_block(RESULT_RANGE_STATUS, RESULT_BLOCK_BYTES)
        self.write_u8(SYSTEM_INTERRUPT_CLEAR, 0x01)
        return Measurement(range_mm=block[10] << 8 | block[11],
                           device_status=(block[0] & 0x78) >> 3)
