"""VL53L0X sensors and a TCA9548A I2C multiplexer, emulated behind the smbus2.SMBus methods,
since the test machines have no I2C bus (no /dev/i2c-*, no i2c-stub module). The process
tests build their benches of these devices (tests/fixtures/benches.py); the digital twin
(sim/twin.py) sets each sensor's `range_mm` and `device_status` as it goes."""

from __future__ import annotations

import errno
import math
import time
from collections.abc import Mapping, Sequence
from typing import Protocol

from drivers import vl53l0x as reg

VALID = 11
"""Device range status of a valid range."""
SIGNAL_FAIL = 4
NO_TARGET_MM = 8190
BLOCK_MAX = 32
"""smbus2's I2C_SMBUS_BLOCK_MAX."""
BOOT_S = 0.0012
"""tBOOT, the boot time after power-up or XSHUT release (DS11555: 1.2 ms max)."""
CALIBRATION_S = 0.003
"""How long a VHV or phase reference calibration takes here. DS11555 gives no figure;
ST's API polls for it, so only "short against a measurement" matters."""

POWER_ON_REGISTERS: dict[tuple[int, int], int] = {
    # DS11555, I2C interface, reference registers
    (0, reg.IDENTIFICATION_MODEL_ID): reg.MODEL_ID,  # 0xC0
    (0, 0xC1): 0xAA,
    (0, 0xC2): 0x10,
    (0, reg.PRE_RANGE_CONFIG_TIMEOUT_MACROP_HI): 0x00,  # 0x51-0x52 = 0x0099
    (0, reg.PRE_RANGE_CONFIG_TIMEOUT_MACROP_HI + 1): 0x99,
    (0, 0x61): 0x00,  # 0x61-0x62 = 0x0000
    (0, 0x62): 0x00,
    (0, reg.I2C_SLAVE_DEVICE_ADDRESS): reg.DEFAULT_ADDRESS,
    # Not in DS11555: the values of ST's DefaultTuningSettings (vl53l0x_tuning.h), the
    # 14 and 10 PCLK VCSEL periods, and every sequence step enabled (the
    # SYSTEM_SEQUENCE_CONFIG VL53L0X_DataInit writes), so that the budget the API reads
    # before and after its init is about 33 ms (34.0 ms).
    (0, reg.SYSTEM_SEQUENCE_CONFIG): 0xFF,
    (0, reg.MSRC_CONFIG_TIMEOUT_MACROP): 0x25,
    (0, reg.PRE_RANGE_CONFIG_VCSEL_PERIOD): 0x06,
    (0, reg.FINAL_RANGE_CONFIG_VCSEL_PERIOD): 0x04,
    (0, reg.FINAL_RANGE_CONFIG_TIMEOUT_MACROP_HI): 0x01,
    (0, reg.FINAL_RANGE_CONFIG_TIMEOUT_MACROP_HI + 1): 0xFE,
}
"""Page-0 registers after power-up, (page, register) -> value; any other reads 0."""
CALIBRATION_STEPS = 0x03
"""SYSTEM_SEQUENCE_CONFIG bits 1:0, the VHV (0x01) and phase (0x02) calibration steps."""


def nack() -> OSError:
    return OSError(errno.EREMOTEIO, "Remote I/O error")


class Device(Protocol):
    """What the bus needs of a device."""

    address: int

    def answers(self) -> bool: ...
    def transfer(self) -> None: ...
    def receive(self, data: Sequence[int]) -> None: ...
    def send(self, length: int) -> list[int]: ...
    def downstream(self) -> list[Device]: ...


def timing_budget_us(registers: Mapping[tuple[int, int], int]) -> int:
    """The measurement timing budget page-0 `registers` give, in us, as
    VL53L0X_get_measurement_timing_budget_micro_seconds computes it, over
    SYSTEM_SEQUENCE_CONFIG, the VCSEL periods and the step timeouts."""

    def r(register: int) -> int:
        return registers.get((0, register), 0)

    def to_us(mclks: int, vcsel_register: int) -> int:
        pclks = (r(vcsel_register) + 1) << 1
        period_ns = (reg.MACRO_PERIOD_VCLKS * pclks * reg.PLL_PERIOD_PS + 500) // 1000
        return (mclks * period_ns + period_ns // 2) // 1000

    def timeout_mclks(high: int) -> int:
        value = r(high) << 8 | r(high + 1)
        return ((value & 0xFF) << (value >> 8)) + 1

    steps = reg.SequenceSteps.of(r(reg.SYSTEM_SEQUENCE_CONFIG))
    msrc_us = to_us(r(reg.MSRC_CONFIG_TIMEOUT_MACROP) + 1, reg.PRE_RANGE_CONFIG_VCSEL_PERIOD)
    pre_mclks = timeout_mclks(reg.PRE_RANGE_CONFIG_TIMEOUT_MACROP_HI)
    budget = reg.START_OVERHEAD_GET_US + reg.END_OVERHEAD_US
    if steps.tcc:
        budget += msrc_us + reg.TCC_OVERHEAD_US
    if steps.dss:
        budget += 2 * (msrc_us + reg.DSS_OVERHEAD_US)
    elif steps.msrc:
        budget += msrc_us + reg.MSRC_OVERHEAD_US
    if steps.pre_range:
        budget += to_us(pre_mclks, reg.PRE_RANGE_CONFIG_VCSEL_PERIOD) + reg.PRE_RANGE_OVERHEAD_US
    if steps.final_range:
        final_mclks = timeout_mclks(reg.FINAL_RANGE_CONFIG_TIMEOUT_MACROP_HI)
        if steps.pre_range:
            final_mclks -= pre_mclks
        budget += (to_us(final_mclks, reg.FINAL_RANGE_CONFIG_VCSEL_PERIOD)
                   + reg.FINAL_RANGE_OVERHEAD_US)
    return budget


class EmulatedVL53L0X:
    """One VL53L0X: registers per page, the boot and the ranging state machine.
    `address` is where it starts (as if moved there after power-up); the NVM arguments
    are what the unit keeps over a power cycle. After ST DS11555 and the register behaviour
    of ST's API STSW-IMG005:

    - the first byte of a write is the register index, the bytes after it go to the index
      and the ones after (auto-increment); a read starts at the index (DS11555, I2C
      interface). 0xFF selects the register page of the accesses that follow.
    - power-up or XSHUT release: the device boots for `boot_s` (tBOOT, 1.2 ms max in
      DS11555), not answering, then waits at 0x29 with its power-on registers: the
      reference registers of DS11555 (0xC0 = 0xEE, 0xC1 = 0xAA, 0xC2 = 0x10, 0x51-0x52 =
      0x0099, 0x61-0x62 = 0x0000) and the timing registers, its NVM contents (reference
      SPAD info and map, the stop variable) and ranging stopped.
    - writing I2C_SLAVE_DEVICE_ADDRESS moves it until the next power-down or XSHUT.
    - SYSRANGE_START 0x01 starts one measurement, 0x02 back-to-back ranging (0x01 again
      stops it). A measurement takes the timing budget the registers give at its start
      (`timing_budget_us`); back-to-back ranging completes one measurement per budget. A
      start whose sequence holds only the VHV or phase calibration step (what
      VL53L0X_perform_ref_calibration writes) takes `calibration_s`. A completed
      measurement raises RESULT_INTERRUPT_STATUS (new sample ready) until
      SYSTEM_INTERRUPT_CLEAR, and holds the range and device range status it was given
      (8190 for no target) in the result block at RESULT_RANGE_STATUS.
    """

    def __init__(self, *, address: int = reg.DEFAULT_ADDRESS, range_mm: int = 500,
                 device_status: int = VALID, powered: bool = True, spad_count: int = 5,
                 aperture: bool = True,
                 nvm_spad_map: Sequence[int] = (0xFF, 0xAF, 0xFF, 0xFF, 0xFF, 0x3F),
                 stop_variable: int = 0x3C, spad_info_polls: int = 2,
                 boot_s: float = BOOT_S, calibration_s: float = CALIBRATION_S) -> None:
        self.range_mm = range_mm
        self.device_status = device_status
        self.boot_s = boot_s
        self.calibration_s = calibration_s
        self.spad_info_polls = spad_info_polls
        self.stalled = False
        """Ranging never completes (a hung device)."""
        self.failing = 0.0
        """Transfers still to refuse (math.inf: all)."""
        self.fail_once_ranging = 0.0
        """Transfers to refuse once back-to-back ranging starts."""
        self.writes: list[tuple[int, int, int]] = []
        """Every (page, register, value) written."""
        self.measurements = 0
        self.calibrations: list[int] = []
        """SYSRANGE_START values of the calibration starts."""
        self.power_on_registers = {
            **POWER_ON_REGISTERS,
            (1, reg.STOP_VARIABLE): stop_variable,
            (7, reg.NVM_DATA_SPAD_INFO): spad_count | (0x80 if aperture else 0),
            **{(0, reg.GLOBAL_CONFIG_SPAD_ENABLES_REF_0 + i): b
               for i, b in enumerate(nvm_spad_map)},
        }
        self._powered = powered
        self._reset()
        self.booted_at = 0.0
        """When it answers (monotonic); constructed devices have long booted."""
        if address != reg.DEFAULT_ADDRESS:
            self.registers[(0, reg.I2C_SLAVE_DEVICE_ADDRESS)] = address

    def _reset(self) -> None:
        """Power-on state: registers, page, index, ranging stopped."""
        self.registers = dict(self.power_on_registers)
        self.page = 0
        self.index = 0
        self.continuous = False
        self.due = math.inf
        """When the measurement under way completes."""
        self.period_s = 0.0
        """Back-to-back: the timing budget of each measurement."""
        self.calibrating = False
        self._nvm_polls_left = -1

    @property
    def address(self) -> int:
        return self.registers[(0, reg.I2C_SLAVE_DEVICE_ADDRESS)] & 0x7F

    @property
    def powered(self) -> bool:
        """XSHUT high and supply on; switching it on boots the device afresh."""
        return self._powered

    @powered.setter
    def powered(self, on: bool) -> None:
        if on and not self._powered:
            self._reset()
            self.booted_at = time.monotonic() + self.boot_s
        self._powered = on

    def power_cycle(self) -> None:
        """Supply (or XSHUT) off and on: back at 0x29 with the power-on registers."""
        self.powered = False
        self.powered = True

    def reset_in_place(self) -> None:
        """Registers and ranging back to power-on, the address kept (as a reset that
        the driver does not see as a missing sensor)."""
        address = self.address
        self._reset()
        self.registers[(0, reg.I2C_SLAVE_DEVICE_ADDRESS)] = address

    def timing_budget_s(self) -> float:
        """The measurement timing budget its registers give now."""
        return timing_budget_us(self.registers) / 1e6

    # -- what the bus calls ---------------------------------------------------------

    def answers(self) -> bool:
        return self._powered and time.monotonic() >= self.booted_at

    def downstream(self) -> list[Device]:
        return []

    def transfer(self) -> None:
        """Start a transfer: refuse it while failing, complete what is due by now."""
        if self.failing > 0:
            self.failing -= 1
            raise nack()
        self._run()

    def receive(self, data: Sequence[int]) -> None:
        self.index = data[0]
        for value in data[1:]:
            self.write(self.index, value)
            self.index = (self.index + 1) & 0xFF

    def send(self, length: int) -> list[int]:
        out = []
        for _ in range(length):
            out.append(self.read(self.index))
            self.index = (self.index + 1) & 0xFF
        return out

    # -- registers -------------------------------------------------------------------

    def read(self, register: int) -> int:
        if register == reg.PAGE_SELECT:
            return self.page
        key = (self.page, register)
        if key == (7, reg.NVM_STROBE) and self._nvm_polls_left >= 0:
            if self._nvm_polls_left == 0:
                return 0x10
            self._nvm_polls_left -= 1
            return 0x00
        return self.registers.get(key, 0x00)

    def write(self, register: int, value: int) -> None:
        assert 0 <= value <= 0xFF, f"register 0x{register:02X} written {value}"
        self.writes.append((self.page, register, value))
        if register == reg.PAGE_SELECT:
            self.page = value
            return
        key = (self.page, register)
        self.registers[key] = value
        if key == (0, reg.SYSTEM_INTERRUPT_CLEAR) and value & 0x01:
            self.registers[(0, reg.RESULT_INTERRUPT_STATUS)] = 0
        elif key == (0, reg.SYSRANGE_START):
            self._start(value)
        elif key == (7, reg.NVM_STROBE):
            self._nvm_polls_left = self.spad_info_polls if value == 0 else -1

    # -- ranging ---------------------------------------------------------------------

    def _start(self, value: int) -> None:
        self.registers[(0, reg.SYSRANGE_START)] = 0  # the start bit clears itself
        now = time.monotonic()
        if value & reg.SYSRANGE_MODE_BACKTOBACK:
            self.continuous, self.calibrating = True, False
            self.period_s = self.timing_budget_s()
            self.due = now + self.period_s
            self.failing += self.fail_once_ranging
        elif value & reg.SYSRANGE_MODE_SINGLESHOT:
            if self.continuous:
                self.continuous, self.due = False, math.inf
                return
            sequence = self.registers.get((0, reg.SYSTEM_SEQUENCE_CONFIG), 0)
            self.calibrating = not sequence & ~CALIBRATION_STEPS
            if self.calibrating:
                self.calibrations.append(value)
                self.due = now + self.calibration_s
            else:
                self.due = now + self.timing_budget_s()

    def _run(self) -> None:
        """Complete the measurement due by now (back-to-back: the latest one)."""
        now = time.monotonic()
        if self.stalled or now < self.due:
            return
        if self.continuous:
            while self.due <= now:
                self.due += self.period_s
        else:
            self.due = math.inf
        self._complete()

    def _complete(self) -> None:
        if not self.calibrating:
            self.measurements += 1
            result = [0] * reg.RESULT_BLOCK_BYTES
            result[0] = (self.device_status & 0x0F) << 3
            result[10], result[11] = self.range_mm >> 8 & 0xFF, self.range_mm & 0xFF
            for i, byte in enumerate(result):
                self.registers[(0, reg.RESULT_RANGE_STATUS + i)] = byte
        self.registers[(0, reg.RESULT_INTERRUPT_STATUS)] = reg.INTERRUPT_NEW_SAMPLE_READY


class EmulatedTCA9548A:
    """A TCA9548A at `address` (0x70-0x77, pins A2-A0) with `channels`: channel number
    (0-7) -> the devices wired to it. After TI SCPS207: one 8-bit control register, written
    by any write message (the last byte received counts) and returned by every byte read;
    bit n connects downstream channel n, several at once; power-up and reset state 0, no
    channel. The devices behind a channel are on the bus only while it is connected."""

    def __init__(self, address: int = 0x70,
                 channels: Mapping[int, Sequence[Device]] | None = None,
                 powered: bool = True) -> None:
        if not 0x70 <= address <= 0x77:
            raise ValueError(f"a TCA9548A address is 0x70-0x77, not 0x{address:02X}")
        self.address = address
        self.channels = {c: list(d) for c, d in (channels or {}).items()}
        if any(not 0 <= c <= 7 for c in self.channels):
            raise ValueError(f"TCA9548A channels are 0-7, not {sorted(self.channels)}")
        self.powered = powered
        self.control = 0x00
        """The control register: bit n connects channel n."""

    def reset(self) -> None:
        """RESET low, or a power cycle: no channel."""
        self.control = 0x00

    def answers(self) -> bool:
        return self.powered

    def transfer(self) -> None:
        pass

    def receive(self, data: Sequence[int]) -> None:
        if data:
            self.control = data[-1] & 0xFF

    def send(self, length: int) -> list[int]:
        return [self.control] * length

    def downstream(self) -> list[Device]:
        if not self.powered:
            return []
        return [d for c, devices in sorted(self.channels.items()) if self.control >> c & 1
                for d in devices]


class EmulatedBus:
    """The smbus2.SMBus methods, over emulated devices (multiplexers with theirs).

    Each call is one I2C message (or a write then a read with a repeated start): the bytes
    written after the address go to the device, the bytes read come from it. Every device
    at the address takes a write, and the bytes of two devices answering one read collide
    (wired AND), as on a real bus. An address no device acknowledges raises OSError 121
    (EREMOTEIO), as smbus2 does on a Raspberry Pi; blocks longer than smbus2's 32 bytes
    raise its ValueError."""

    def __init__(self, devices: Sequence[Device]) -> None:
        self.devices = list(devices)
        self.closed = False

    def _on_bus(self) -> list[Device]:
        found, todo = [], list(self.devices)
        while todo:
            device = todo.pop(0)
            found.append(device)
            todo.extend(device.downstream())
        return found

    def _message(self, address: int, write: Sequence[int], read: int) -> list[int]:
        """One transfer at `address`: `write` bytes, then (repeated start) `read` bytes."""
        assert not self.closed, "bus used after close"
        found = [d for d in self._on_bus() if d.address == address and d.answers()]
        if not found:
            raise nack()
        for device in found:
            device.transfer()
        if write:
            for device in found:
                device.receive(write)
        out = [0xFF] * read
        for device in found:
            out = [o & b for o, b in zip(out, device.send(read), strict=True)]
        return out

    def read_byte_data(self, i2c_addr: int, register: int, force: bool | None = None) -> int:
        return self._message(i2c_addr, [register], 1)[0]

    def write_byte_data(self, i2c_addr: int, register: int, value: int,
                        force: bool | None = None) -> None:
        self._message(i2c_addr, [register, value], 0)

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int,
                            force: bool | None = None) -> list[int]:
        if length > BLOCK_MAX:
            raise ValueError(f"Desired block length over {BLOCK_MAX} bytes")
        return self._message(i2c_addr, [register], length)

    def write_i2c_block_data(self, i2c_addr: int, register: int, data: Sequence[int],
                             force: bool | None = None) -> None:
        if len(data) > BLOCK_MAX:
            raise ValueError(f"Data length cannot exceed {BLOCK_MAX} bytes")
        self._message(i2c_addr, [register, *data], 0)

    def read_byte(self, i2c_addr: int, force: bool | None = None) -> int:
        return self._message(i2c_addr, [], 1)[0]

    def write_byte(self, i2c_addr: int, value: int, force: bool | None = None) -> None:
        self._message(i2c_addr, [value], 0)

    def close(self) -> None:
        self.closed = True
