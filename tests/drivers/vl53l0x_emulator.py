"""A VL53L0X register model behind the smbus2.SMBus methods the driver uses.

This machine has no I2C bus (no /dev/i2c-*, no i2c-stub module), so the device is
emulated at the smbus2 API boundary: `EmulatedBus` answers read_byte_data,
write_byte_data, read_i2c_block_data and write_i2c_block_data like a bus with
VL53L0X devices on it. Each `EmulatedVL53L0X` keeps its registers per page (0xFF
selects the page), answers the model id 0xEE, moves when I2C_SLAVE_DEVICE_ADDRESS is
written, runs single-shot measurements (the reference calibrations) and back-to-back
ranging at its own period on the wall clock, raises the interrupt status when a result
is ready and drops it when it is cleared, and reports the range and device range status
it is given (8190 for no target). Devices held in reset (XSHUT low) do not answer; two
devices at one address both take a write and their reads collide (wired AND), as on a
real bus. An absent address raises OSError 121, as smbus2 does on a Raspberry Pi.

The `bench_*` factories build the emulated benches the process tests run
(`--bus-factory tests.drivers.vl53l0x_emulator:bench_three`).
"""

from __future__ import annotations

import errno
import math
import time
from collections.abc import Sequence

from drivers import vl53l0x as reg

VALID = 11
"""Device range status of a valid range."""
SIGNAL_FAIL = 4
NO_TARGET_MM = 8190
BLOCK_MAX = 32
"""smbus2's I2C_SMBUS_BLOCK_MAX."""


def nack() -> OSError:
    return OSError(errno.EREMOTEIO, "Remote I/O error")


class EmulatedVL53L0X:
    """One device: registers per page and the ranging state machine."""

    def __init__(self, *, address: int = reg.DEFAULT_ADDRESS, range_mm: int = 500,
                 device_status: int = VALID, period_s: float = 0.033, powered: bool = True,
                 spad_count: int = 5, aperture: bool = True,
                 nvm_spad_map: Sequence[int] = (0xFF, 0xAF, 0xFF, 0xFF, 0xFF, 0x3F),
                 stop_variable: int = 0x3C, spad_info_polls: int = 2) -> None:
        self.address = address
        self.range_mm = range_mm
        self.device_status = device_status
        self.period_s = period_s
        self.powered = powered
        """XSHUT high: the device answers."""
        self.stalled = False
        """Ranging never completes (a hung device)."""
        self.failing = 0.0
        """Transfers still to refuse (math.inf: all)."""
        self.fail_once_ranging = 0.0
        """Transfers to refuse once back-to-back ranging starts."""
        self.page = 0
        self.registers: dict[tuple[int, int], int] = {
            (0, reg.IDENTIFICATION_MODEL_ID): reg.MODEL_ID,
            (1, reg.STOP_VARIABLE): stop_variable,
            (7, reg.NVM_DATA_SPAD_INFO): spad_count | (0x80 if aperture else 0),
        }
        for i, byte in enumerate(nvm_spad_map):
            self.registers[(0, reg.GLOBAL_CONFIG_SPAD_ENABLES_REF_0 + i)] = byte
        self.spad_info_polls = spad_info_polls
        self._nvm_polls_left = -1
        self.writes: list[tuple[int, int, int]] = []
        """Every (page, register, value) written."""
        self.continuous = False
        self.next_due = 0.0
        self.measurements = 0
        self.calibrations: list[int] = []
        """SYSRANGE_START values of the single-shot starts (the reference calibrations)."""

    # -- what the bus calls ---------------------------------------------------------

    def transfer(self) -> None:
        """Count a transfer; refuse it while the device is failing."""
        if self.failing > 0:
            self.failing -= 1
            raise nack()

    def read(self, register: int) -> int:
        if register == reg.PAGE_SELECT:
            return self.page
        key = (self.page, register)
        if key == (0, reg.RESULT_INTERRUPT_STATUS):
            self._run()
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
        if key == (0, reg.I2C_SLAVE_DEVICE_ADDRESS):
            self.address = value & 0x7F
        elif key == (0, reg.SYSTEM_INTERRUPT_CLEAR) and value & 0x01:
            self.registers[(0, reg.RESULT_INTERRUPT_STATUS)] = 0
        elif key == (0, reg.SYSRANGE_START):
            self._start(value)
        elif key == (7, reg.NVM_STROBE):
            self._nvm_polls_left = self.spad_info_polls if value == 0 else -1

    # -- behaviour -----------------------------------------------------------------

    def _start(self, value: int) -> None:
        self.registers[(0, reg.SYSRANGE_START)] = 0  # the start bit clears itself
        if value & reg.SYSRANGE_MODE_BACKTOBACK:
            self.continuous = True
            self.next_due = time.monotonic() + self.period_s
            self.failing += self.fail_once_ranging
        elif value & reg.SYSRANGE_MODE_SINGLESHOT:
            if self.continuous:
                self.continuous = False
            else:
                self.calibrations.append(value)
                self._complete()

    def _run(self) -> None:
        """Complete the back-to-back measurements due by now."""
        now = time.monotonic()
        if self.continuous and not self.stalled and now >= self.next_due:
            while self.next_due <= now:
                self.next_due += self.period_s
            self._complete()

    def _complete(self) -> None:
        self.measurements += 1
        result = [0] * reg.RESULT_BLOCK_BYTES
        result[0] = (self.device_status & 0x0F) << 3
        result[10], result[11] = self.range_mm >> 8 & 0xFF, self.range_mm & 0xFF
        for i, byte in enumerate(result):
            self.registers[(0, reg.RESULT_RANGE_STATUS + i)] = byte
        self.registers[(0, reg.RESULT_INTERRUPT_STATUS)] = reg.INTERRUPT_NEW_SAMPLE_READY


class EmulatedBus:
    """The smbus2.SMBus methods the driver uses, over emulated devices."""

    def __init__(self, devices: Sequence[EmulatedVL53L0X]) -> None:
        self.devices = list(devices)
        self.closed = False

    def _at(self, address: int) -> list[EmulatedVL53L0X]:
        assert not self.closed, "bus used after close"
        found = [d for d in self.devices if d.powered and d.address == address]
        if not found:
            raise nack()
        for device in found:
            device.transfer()
        return found

    def read_byte_data(self, i2c_addr: int, register: int, force: bool | None = None) -> int:
        value = 0xFF
        for device in self._at(i2c_addr):
            value &= device.read(register)
        return value

    def write_byte_data(self, i2c_addr: int, register: int, value: int,
                        force: bool | None = None) -> None:
        for device in self._at(i2c_addr):
            device.write(register, value)

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int,
                            force: bool | None = None) -> list[int]:
        if length > BLOCK_MAX:
            raise ValueError(f"Desired block length over {BLOCK_MAX} bytes")
        out = [0xFF] * length
        for device in self._at(i2c_addr):
            out = [o & device.read(register + i) for i, o in enumerate(out)]
        return out

    def write_i2c_block_data(self, i2c_addr: int, register: int, data: Sequence[int],
                             force: bool | None = None) -> None:
        if len(data) > BLOCK_MAX:
            raise ValueError(f"Data length cannot exceed {BLOCK_MAX} bytes")
        for device in self._at(i2c_addr):
            for i, value in enumerate(data):
                device.write(register + i, value)

    def close(self) -> None:
        self.closed = True


# -- benches for the process tests: factories called with the bus number ---------------


def bench_three(bus: int) -> EmulatedBus:
    """Sensors 0 and 1 already moved to 0x30 and 0x31, sensor 2 still at 0x29. Sensor 0 sees
    a target at 250 mm, sensor 1 nothing (8190), sensor 2 a weak return (signal fail)."""
    return EmulatedBus([
        EmulatedVL53L0X(address=0x30, range_mm=250),
        EmulatedVL53L0X(address=0x31, range_mm=NO_TARGET_MM),
        EmulatedVL53L0X(range_mm=300, device_status=SIGNAL_FAIL),
    ])


def bench_sensor_1_missing(bus: int) -> EmulatedBus:
    """Nothing at 0x31 and nothing waiting at 0x29."""
    return EmulatedBus([EmulatedVL53L0X(address=0x30), EmulatedVL53L0X(address=0x32)])


def bench_sensor_2_dies(bus: int) -> EmulatedBus:
    """All three answer through init; sensor 2 stops answering once ranging starts."""
    devices = [EmulatedVL53L0X(address=a, range_mm=400) for a in (0x30, 0x31, 0x32)]
    devices[2].fail_once_ranging = math.inf
    return EmulatedBus(devices)
