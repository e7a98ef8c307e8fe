"""The daisy chain of Dynamixel XM430-W210-R servos, through the ROBOTIS Dynamixel SDK,
Protocol 2.0: the bus exchanges the driver (drivers/dynamixel.py) is built of
(docs/hardware.md has the timing)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import serial
from dynamixel_sdk import COMM_SUCCESS, GroupSyncRead, GroupSyncWrite, PacketHandler, PortHandler
from numpy.typing import NDArray

from drivers import xm430
from tendril.config import Motors

STATE_REGISTERS = (xm430.TORQUE_ENABLE, xm430.HARDWARE_ERROR_STATUS, xm430.PRESENT_CURRENT,
                   xm430.PRESENT_POSITION, xm430.PRESENT_TEMPERATURE)
"""What a cycle reads of each servo: mapped by indirect addressing, in this order, to
Indirect Data 1.. so that one SYNC READ gets them all (e-Manual, Indirect Address)."""
STATE_BYTES = sum(r.size for r in STATE_REGISTERS)
STATE_ADDRESSES = tuple(xm430.INDIRECT_DATA_1.address + sum(r.size for r in STATE_REGISTERS[:i])
                        for i in range(len(STATE_REGISTERS)))
"""Where each of STATE_REGISTERS lands in the indirect data block."""
STATE_SOURCES = tuple(r.address + i for r in STATE_REGISTERS for i in range(r.size))
"""The address each byte of the block stands for: Indirect Address 1.. hold these."""
INDIRECT_BYTES = [b for a in STATE_SOURCES for b in xm430.to_bytes(xm430.indirect_address(1), a)]
MIRROR_TOLERANCE = (0, 0, 4, 8, 1)
"""How well each value of the block and a direct READ of it, a few ms apart, agree (the
servo's torque is off when they are compared): current units, ticks, degrees."""
SETUP_ATTEMPTS = 5
"""Tries of each set-up exchange: a status lost on a noisy bus is not a missing servo."""
RESYNC_S = 0.02
"""After a failed exchange, the wait for a late status to arrive before it is dropped; a
set-up exchange doubles it at each try (20, 40, 80, 160 ms), so that its five tries span
0.3 s: a bus held up that long (a servo still booting, the USB adapter's host busy) is
not a missing servo."""
HW_ERROR_NAMES = {xm430.INPUT_VOLTAGE_ERROR: "input voltage",
                  xm430.OVERHEATING_ERROR: "overheating",
                  xm430.MOTOR_ENCODER_ERROR: "motor encoder",
                  xm430.ELECTRICAL_SHOCK_ERROR: "electrical shock",
                  xm430.OVERLOAD_ERROR: "overload"}
CHECK_PORT = ("check that the USB interface (U2D2) is plugged in and named so "
              "(`ls /dev/ttyUSB*`), that you may open it (the dialout group: "
              "`sudo usermod -aG dialout $USER`, then log in again), that no other program "
              "holds it; or name the port: motors.port in the config, or --set "
              "motors.port=PORT on the command")
CHECK_CHAIN = ("check the servos' 12 V supply, the baud rate (motors.baudrate; the factory "
               "setting is 57600), the ids (motors.ids; Dynamixel Wizard scans for them) and the "
               "daisy-chain cables")

T = TypeVar("T")


class DriverError(RuntimeError):
    """The servos cannot be driven; the message says what to check."""


class CommError(RuntimeError):
    """One bus exchange failed: no, or a corrupt, status packet."""


def describe_hw_error(bits: int) -> str:
    """The Hardware Error Status(70) bits in words (e-Manual, Shutdown(63))."""
    return ", ".join(name for bit, name in HW_ERROR_NAMES.items() if bits & bit) or f"{bits:#04x}"


@dataclass(frozen=True)
class Reading:
    """One read of every servo's block, in `motors.ids` order."""

    torque_on: NDArray[np.bool_]
    torque_byte: NDArray[np.int64]
    hw_error: NDArray[np.int64]
    current_ma: NDArray[np.float64]
    position_ticks: NDArray[np.int64]
    temperature_c: NDArray[np.float64]


READ_WAIT_S = 0.002
"""How long one read of the port waits for the bytes it asks for. The SDK opens the port
without waiting and reads it in a loop until the status is whole or its packet timeout has
passed: at 57600 baud that loop took 19 ms of CPU in a 40 ms cycle (1 Mbps: 2 ms;
benchmarks/bench_servo_bus.py). A read returns as soon as its bytes are in, so waiting
costs no latency; the SDK notices its packet timeout up to this much later."""


class ServoChain:
    """The daisy chain of `motors.ids` on `motors.port`."""

    def __init__(self, motors: Motors) -> None:
        self.motors = motors
        self.ids = motors.ids
        self.port = PortHandler(motors.port)
        self.packets = PacketHandler(2.0)
        self.fast = False
        """Whether a cycle reads with FAST SYNC READ."""
        self._state = GroupSyncRead(self.port, self.packets, xm430.INDIRECT_DATA_1.address,
                                    STATE_BYTES)
        for dxl_id in self.ids:
            self._state.addParam(dxl_id)

    # -- the port -------------------------------------------------------------------

    def open(self) -> str | None:
        """Open the port at `motors.baudrate` (the SDK opens it when it sets the rate), its
        reads waiting READ_WAIT_S for their bytes, and ask for low latency, which on Linux
        sets an FTDI interface's (the U2D2's) latency timer to 1 ms instead of 16 (ROBOTIS,
        USB Latency Setting); why it could not, if not (a pseudo-terminal, another chip,
        another system), else None."""
        try:
            opened = self.port.setBaudRate(self.motors.baudrate)
        except serial.SerialException as e:
            raise DriverError(f"cannot open the servo port {self.motors.port}: {e}; "
                              f"{CHECK_PORT}") from None
        if not opened:
            raise DriverError(f"motors.baudrate = {self.motors.baudrate} is not a rate the "
                              "Dynamixel SDK can set; the servos' factory rate is 57600")
        self.port.ser.timeout = READ_WAIT_S
        try:
            self.port.ser.set_low_latency_mode(True)
        except (ValueError, AttributeError) as e:
            return str(e)
        return None

    @property
    def is_open(self) -> bool:
        return self.port.is_open

    def close(self) -> None:
        self.port.closePort()

    # -- set-up ---------------------------------------------------------------------

    def check_models(self) -> None:
        """Every servo answers, is an XM430-W210; FAST SYNC READ if all have it."""
        models = {dxl_id: self._ping(dxl_id) for dxl_id in self.ids}
        missing = [i for i, model in models.items() if model is None]
        if missing:
            answering = [i for i, model in models.items() if model is not None]
            raise DriverError(
                f"servos {missing} of motors.ids do not answer on {self.motors.port} at "
                f"{self.motors.baudrate} baud (answering: {answering or 'none'}); {CHECK_CHAIN}")
        wrong = {i: m for i, m in models.items() if m != xm430.MODEL_XM430_W210}
        if wrong:
            raise DriverError(f"servos of another model {wrong} (id: model number): the driver "
                              f"drives XM430-W210 ({xm430.MODEL_XM430_W210}) only")
        firmware = [self.read_register(i, xm430.FIRMWARE_VERSION) for i in self.ids]
        self.fast = min(firmware) >= xm430.FAST_SYNC_READ_FIRMWARE

    def scan(self) -> dict[int, tuple[int, int]]:
        """Every servo that answers a broadcast PING at motors.baudrate: id -> (model
        number, firmware version) (e-Manual, Protocol 2.0, Ping: each answers in turn)."""
        found, _ = self.packets.broadcastPing(self.port)
        return {dxl_id: (model, firmware) for dxl_id, (model, firmware) in found.items()}

    def configure(self, dxl_id: int) -> str | None:
        """Set servo `dxl_id` up for the arm, its torque left off; its hardware error in
        words instead, if it has one (its torque stays off).

        Operating Mode 5, current-based position control (multi-turn like extended position
        mode 4, and the only position mode that applies the current limit: e-Manual, Current
        Limit(38)), a velocity-based profile (Drive Mode bit 2 cleared; the direction bit is
        left as it is), Current Limit and Goal Current from `motors.current_limit_ma`,
        Profile Velocity and Acceleration (after the mode: a mode change resets them), and
        indirect addresses that gather what a cycle reads into one block. EEPROM registers
        are written only when they differ (they live in flash). The block is then checked
        against the registers it stands for (`_check_mirror`): a servo (or an emulator)
        without indirect addressing would otherwise read as all zeros."""
        motors = self.motors
        self.write_register(dxl_id, xm430.TORQUE_ENABLE, 0)
        if bits := self.read_register(dxl_id, xm430.HARDWARE_ERROR_STATUS):
            return describe_hw_error(bits)
        limit = xm430.units(motors.current_limit_ma, xm430.CURRENT_UNIT_MA,
                            xm430.CURRENT_LIMIT_MAX)
        self.write_eeprom(dxl_id, xm430.OPERATING_MODE, xm430.CURRENT_BASED_POSITION_MODE)
        drive_mode = self.read_register(dxl_id, xm430.DRIVE_MODE)  # the profile in rpm, not ms
        self.write_eeprom(dxl_id, xm430.DRIVE_MODE, drive_mode & ~xm430.TIME_BASED_PROFILE)
        self.write_eeprom(dxl_id, xm430.CURRENT_LIMIT, limit)
        self._write_bytes(dxl_id, xm430.INDIRECT_ADDRESS_1.address, INDIRECT_BYTES,
                          "Indirect Address 1..")
        self.write_register(dxl_id, xm430.GOAL_CURRENT, limit)
        self.write_register(dxl_id, xm430.PROFILE_ACCELERATION, xm430.units(
            motors.profile_acceleration_rpm2, xm430.PROFILE_ACCELERATION_UNIT_RPM2,
            xm430.PROFILE_MAX))
        self.write_register(dxl_id, xm430.PROFILE_VELOCITY, xm430.units(
            motors.profile_velocity_rpm, xm430.PROFILE_VELOCITY_UNIT_RPM, xm430.PROFILE_MAX))
        self._check_mirror(dxl_id)
        return None

    def choose_read(self) -> str | None:
        """Read every servo once with FAST SYNC READ; if that never answers but SYNC READ
        does, read with SYNC READ from now on and say why."""
        if not self.fast:
            return None
        try:
            self._retried(self.read)
            return None
        except DriverError as e:
            self.fast = False
            self._retried(self.read)
            return str(e).split(f", {SETUP_ATTEMPTS} times")[0]

    def indirect_lost(self, dxl_id: int) -> bool:
        """Whether the servo's Indirect Address 1.. no longer hold the block's addresses:
        they are RAM, so a reboot sets them back to their own Indirect Data."""
        data = self._retried(lambda: self._read_bytes(dxl_id, xm430.INDIRECT_ADDRESS_1.address,
                                                      len(INDIRECT_BYTES)))
        return list(data) != INDIRECT_BYTES

    def hold(self, dxl_id: int, ticks: int) -> None:
        """Goal Position `ticks`, then torque on: the servo holds there."""
        self.write_register(dxl_id, xm430.GOAL_POSITION, int(ticks))
        self.write_register(dxl_id, xm430.TORQUE_ENABLE, 1)

    def _check_mirror(self, dxl_id: int) -> None:
        """The block, read as Indirect Data, agrees with one direct READ of the span its
        registers lie in (Torque Enable(64) .. Present Temperature(146)); that READ's length
        is no other exchange's, so a late status cannot be taken for it."""
        block = self._retried(lambda: self._read_bytes(dxl_id, xm430.INDIRECT_DATA_1.address,
                                                       STATE_BYTES))
        first = STATE_REGISTERS[0].address
        span = self._retried(lambda: self._read_bytes(
            dxl_id, first, STATE_REGISTERS[-1].address + STATE_REGISTERS[-1].size - first))
        for register, at, tolerance in zip(STATE_REGISTERS, STATE_ADDRESSES, MIRROR_TOLERANCE,
                                           strict=True):
            offset = at - STATE_ADDRESSES[0]
            copy = xm430.from_bytes(register, block[offset:offset + register.size])
            direct = xm430.from_bytes(register, span[register.address - first:
                                                     register.address - first + register.size])
            if abs(copy - direct) > tolerance:
                raise DriverError(
                    f"servo {dxl_id}'s Indirect Data do not stand for the addresses written to "
                    f"its Indirect Address 1.. ({register.name} {direct}, its indirect copy "
                    f"{copy}): the driver needs indirect addressing (e-Manual, Indirect "
                    "Address), which every XM430 has; is this an XM430, or an emulator without "
                    "it?")

    # -- a cycle ----------------------------------------------------------------------

    def read(self) -> Reading:
        """Every servo's block: torque, hardware error, current, position, temperature.

        With `write_goal`, one SYNC WRITE, a cycle: FAST SYNC READ, one status packet for
        all, where every servo's firmware has it (v45), else SYNC READ, a status per servo.
        For nine servos that is 59 + 23 + 125 = 207 bytes, the Protocol 2.0 minimum, against
        262 with SYNC READ."""
        try:
            result = self._state.fastSyncRead() if self.fast else self._state.txRxPacket()
        except IndexError:  # the SDK's parser, on a FAST SYNC READ status too short for all
            raise CommError("FAST SYNC READ: a status without every servo's part") from None
        if result != COMM_SUCCESS:
            self._resync()
            kind = "FAST SYNC READ" if self.fast else "SYNC READ"
            raise CommError(f"{kind}: {self.packets.getTxRxResult(result)}")
        values = np.array([[xm430.from_unsigned(r, self._state.getData(dxl_id, a, r.size))
                            for r, a in zip(STATE_REGISTERS, STATE_ADDRESSES, strict=True)]
                           for dxl_id in self.ids], np.int64).T
        torque, hw_error, current, position, temperature = values
        return Reading(torque_on=torque == 1, torque_byte=torque, hw_error=hw_error,
                       current_ma=current * xm430.CURRENT_UNIT_MA, position_ticks=position,
                       temperature_c=temperature.astype(float))

    def write_goal(self, ticks: NDArray[np.int64]) -> None:
        """Goal Position of every servo in one SYNC WRITE (no status comes back)."""
        self._sync_write(xm430.GOAL_POSITION, ticks)

    def torque_off(self) -> None:
        """Torque Enable 0 on every servo at once, in one SYNC WRITE."""
        self._sync_write(xm430.TORQUE_ENABLE, np.zeros(len(self.ids), np.int64))

    def _sync_write(self, register: xm430.Register, values: NDArray[np.int64]) -> None:
        group = GroupSyncWrite(self.port, self.packets, register.address, register.size)
        for dxl_id, value in zip(self.ids, values, strict=True):
            group.addParam(dxl_id, xm430.to_bytes(register, int(value)))
        result = group.txPacket()
        if result != COMM_SUCCESS:
            raise CommError(f"SYNC WRITE of {register.name}: "
                            f"{self.packets.getTxRxResult(result)}")

    # -- single exchanges, tried again on a lost status ------------------------------------

    def read_register(self, dxl_id: int, register: xm430.Register) -> int:
        data = self._retried(lambda: self._read_bytes(dxl_id, register.address, register.size))
        return xm430.from_bytes(register, data)

    def write_register(self, dxl_id: int, register: xm430.Register, value: int) -> None:
        self._write_bytes(dxl_id, register.address, xm430.to_bytes(register, value),
                          register.name)

    def write_eeprom(self, dxl_id: int, register: xm430.Register, value: int) -> None:
        """Write an EEPROM register only when it differs: flash wears."""
        if self.read_register(dxl_id, register) != value:
            self.write_register(dxl_id, register, value)

    def _ping(self, dxl_id: int) -> int | None:
        for _ in range(SETUP_ATTEMPTS):
            model, result, _ = self.packets.ping(self.port, dxl_id)
            if result == COMM_SUCCESS:
                return model
        return None

    def _read_bytes(self, dxl_id: int, address: int, length: int) -> list[int]:
        data, result, error = self.packets.readTxRx(self.port, dxl_id, address, length)
        self._check(dxl_id, result, error, f"reading {length} bytes at {address}")
        if len(data) != length:  # the status of an earlier exchange, come late
            raise CommError(f"servo {dxl_id}, reading {length} bytes at {address}: a status "
                            f"with {len(data)}")
        return list(data)

    def _write_bytes(self, dxl_id: int, address: int, data: list[int], what: str) -> None:
        def write() -> None:
            result, error = self.packets.writeTxRx(self.port, dxl_id, address, len(data), data)
            self._check(dxl_id, result, error, f"writing {what}")

        self._retried(write)

    def _resync(self, tried: int = 0) -> None:
        """After a failed exchange (the `tried`-th try of a set-up exchange): let a status
        still on its way arrive, and drop it, so that it is not taken for the answer to the
        next one (the SDK matches a status by its ID only)."""
        time.sleep(RESYNC_S * 2**tried)
        self.port.clearPort()

    def _check(self, dxl_id: int, result: int, error: int, doing: str) -> None:
        if result != COMM_SUCCESS:
            raise CommError(f"servo {dxl_id}, {doing}: {self.packets.getTxRxResult(result)}")
        if error & ~xm430.ALERT:
            raise DriverError(f"servo {dxl_id} refused {doing}: "
                              f"{self.packets.getRxPacketError(error & ~xm430.ALERT)}")

    def _retried(self, exchange: Callable[[], T]) -> T:
        """`exchange()`, tried again on a communication error; a DriverError on the last."""
        for tried in range(SETUP_ATTEMPTS - 1):
            try:
                return exchange()
            except CommError:
                self._resync(tried)
        try:
            return exchange()
        except CommError as e:
            raise DriverError(f"{e}, {SETUP_ATTEMPTS} times; {CHECK_CHAIN}") from None
