"""Virtual XM430-W210 servos on a pseudo-terminal, speaking Dynamixel Protocol 2.0 after the
ROBOTIS e-Manual: the driver, or any Protocol 2.0 program, opens `bus.port` (the slave side
of a pty) as it would /dev/ttyUSB0; the emulator answers on the master side."""

from __future__ import annotations

import math
import os
import select
import termios
import threading
import time
import tty
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass

from drivers import xm430
from sim.servo_model import profile_speed

HEADER = bytes([0xFF, 0xFF, 0xFD, 0x00])
BROADCAST_ID = 0xFE
STATUS = 0x55
PING, READ, WRITE, FACTORY_RESET, REBOOT = 0x01, 0x02, 0x03, 0x06, 0x08
SYNC_READ, SYNC_WRITE, FAST_SYNC_READ = 0x82, 0x83, 0x8A
FACTORY_RESET_KEEP = {0xFF: (), 0x01: (xm430.ID,), 0x02: (xm430.ID, xm430.BAUD_RATE)}
"""FACTORY RESET's parameter -> the registers it keeps (e-Manual, Factory Reset)."""
MAX_PACKET = 1024
"""Longest packet taken; a longer length field is corruption."""
FIRMWARE = 46
BOOT_S = 0.2
"""Time a servo takes to boot after power-on or a REBOOT, answering nothing meanwhile
(not in the e-Manual: an estimate)."""
ACCELERATION_UNIT = xm430.PROFILE_ACCELERATION_UNIT_RPM2 / 60.0 / xm430.PROFILE_VELOCITY_UNIT_RPM
"""One unit of Profile Acceleration (214.577 rev/min^2) in units of 0.229 rev/min per second."""
BITS_PER_BYTE = 10
"""A start bit, 8 data bits, a stop bit (8N1)."""
PORT_SPEEDS = {getattr(termios, f"B{bps}"): bps for bps in xm430.BAUD_RATES.values()
               if hasattr(termios, f"B{bps}")}
"""termios speed constant -> bits per second, for the rates a servo can take."""


def crc16(data: bytes) -> int:
    """CRC-16 of Protocol 2.0 (e-Manual, CRC Calculation): polynomial 0x8005, initial 0,
    most significant bit first, no final XOR."""
    crc = 0
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005 if crc & 0x8000 else crc << 1) & 0xFFFF
    return crc


def stuff(body: bytes) -> bytes:
    """Instruction and parameters with FD added after every FF FF FD."""
    out = bytearray()
    for byte in body:
        out.append(byte)
        if out[-3:] == b"\xff\xff\xfd":
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes) -> bytes:
    """The inverse of `stuff`: FF FF FD FD -> FF FF FD."""
    out = bytearray()
    stuffed = False
    for byte in body:
        stuffed = byte == 0xFD and out[-3:] == b"\xff\xff\xfd" and not stuffed
        if not stuffed:
            out.append(byte)
    return bytes(out)


def packet(dxl_id: int, instruction: int, params: bytes) -> bytes:
    """A complete packet: header, ID, length, stuffed body, CRC."""
    body = stuff(bytes([instruction]) + params)
    head = HEADER + bytes([dxl_id]) + (len(body) + 2).to_bytes(2, "little")
    return head + body + crc16(head + body).to_bytes(2, "little")


def fast_sync_read_status(parts: list[tuple[int, int, bytes]]) -> bytes:
    """The one status packet of a FAST SYNC READ: after the header, ID 0xFE and the
    STATUS instruction, each servo's (error, ID, data) followed by a CRC, the last of
    which is the packet's own (e-Manual, Protocol 2.0, Fast Sync Read). Each CRC covers
    the packet from its header up to that point."""
    length = 1 + sum(len(data) + 4 for _, _, data in parts)
    out = bytearray(HEADER + bytes([BROADCAST_ID]) + length.to_bytes(2, "little")
                    + bytes([STATUS]))
    for error, dxl_id, data in parts:
        out += bytes([error, dxl_id, *data])
        out += crc16(bytes(out)).to_bytes(2, "little")
    return bytes(out)


class Servo:
    """One virtual XM430-W210: its control table and its horn.

    The XM430's control table (drivers.xm430: initial values, ranges, access), with
    indirect addressing, the EEPROM lock under torque, Homing Offset, and a hardware error
    that clears Torque Enable. A reboot (the instruction, or `power_cycle`) sets the RAM
    back to its initial values, torque off, and counts Present Position again within one
    turn of the horn (e-Manual, Present Position(132)); EEPROM stays. With torque on, the
    horn turns toward Goal Position on the trapezoidal profile of Profile Velocity and
    Profile Acceleration (sim.servo_model's rule, `advance`)."""

    def __init__(self, dxl_id: int, *, position_ticks: int = 0, model: int = xm430.MODEL_XM430_W210,
                 firmware: int = FIRMWARE, baudrate: int = 57600, temperature_c: int = 30,
                 indirect: bool = True) -> None:
        self.id = dxl_id
        self.table = bytearray(xm430.TABLE_END)
        self.silent = False
        """A servo that answers nothing, as one unplugged or unpowered."""
        self.indirect = indirect
        self.fast_sync_read = firmware >= xm430.FAST_SYNC_READ_FIRMWARE
        """Whether it answers FAST SYNC READ (e-Manual: firmware v45 and later)."""
        """Whether Indirect Data stands for its Indirect Address (False: an older model,
        or an emulator, that keeps them as plain memory)."""
        self.temperature_c = temperature_c
        self.current_ma = 0.0
        """The load's current while torque is on (the digital twin sets it)."""
        for register in xm430.REGISTERS:
            if register.address < xm430.EEPROM_END and register.initial is not None:
                self.poke(register, register.initial)
        self.poke(xm430.MODEL_NUMBER, model)
        self.poke(xm430.FIRMWARE_VERSION, firmware)
        self.poke(xm430.ID, dxl_id)
        self.poke(xm430.BAUD_RATE, next(k for k, v in xm430.BAUD_RATES.items() if v == baudrate))
        self.horn_ticks = float(position_ticks)
        """The horn's angle in encoder pulses, counted from where this object was made."""
        self._turn_base = 0
        """Whole turns the servo lost count of at its last boot (a multiple of 4096)."""
        self.booting_until = 0.0
        self.boots = 0
        self.velocity_tps = 0.0
        """The horn's speed, ticks per second."""
        self._ram_defaults()
        self.goal_writes: list[tuple[float, int]] = []
        """(monotonic time, value) of every write that set Goal Position."""
        self.torque_writes: list[tuple[float, int]] = []
        """(monotonic time, value) of every write that set Torque Enable."""
        self._moved_at = time.monotonic()

    # -- the control table ------------------------------------------------------------

    def peek(self, register: xm430.Register) -> int:
        """The register's value, as the servo holds it."""
        raw = self.table[register.address:register.address + register.size]
        return xm430.from_bytes(register, raw)

    def poke(self, register: xm430.Register, value: int) -> None:
        """Set a register from the servo's side (read-only ones included)."""
        self.table[register.address:register.address + register.size] = bytes(
            xm430.to_bytes(register, value))

    @property
    def present_ticks(self) -> int:
        """Present Position: the horn as the servo counts it, Homing Offset added."""
        return round(self.horn_ticks) + self._turn_base + self.peek(xm430.HOMING_OFFSET)

    def read(self, address: int, length: int) -> tuple[int, bytes]:
        """(error, data) of a READ of `length` bytes from `address`."""
        self.advance()
        sources = [self._direct(a) for a in range(address, address + length)]
        if length == 0 or any(a >= xm430.TABLE_END for a in sources):
            return xm430.DATA_LENGTH_ERROR if length == 0 else xm430.ACCESS_ERROR, b""
        return 0, bytes(self.table[a] for a in sources)

    def write(self, address: int, data: bytes) -> int:
        """The error of a WRITE of `data` at `address`; nothing is written on an error."""
        self.advance()
        targets = [self._direct(a) for a in range(address, address + len(data))]
        if not data or any(a >= xm430.TABLE_END for a in targets):
            return xm430.DATA_LENGTH_ERROR if not data else xm430.ACCESS_ERROR
        staged = bytearray(self.table)
        for target, byte in zip(targets, data, strict=True):
            staged[target] = byte
        touched = [r for r in xm430.REGISTERS if any(r.address <= a < r.address + r.size
                                                    for a in targets)]
        touched += [_indirect(a) for a in targets if _indirect(a) is not None]
        for register in touched:
            if error := self._check_write(register, targets, staged):
                return error
        mode_before = self.peek(xm430.OPERATING_MODE)
        self.table[:] = staged
        if self.peek(xm430.OPERATING_MODE) != mode_before:
            self._mode_changed()
        for register, writes in ((xm430.GOAL_POSITION, self.goal_writes),
                                 (xm430.TORQUE_ENABLE, self.torque_writes)):
            if any(r.address == register.address for r in touched):
                writes.append((time.monotonic(), self.peek(register)))
        return 0

    def _check_write(self, register: xm430.Register, targets: list[int],
                     staged: bytearray) -> int:
        """The error of writing `register` (e-Manual, Protocol 2.0, Status Packet: Access,
        Data Length, Data Range, Data Limit errors), 0 if it may be written."""
        covered = all(a in targets for a in range(register.address,
                                                  register.address + register.size))
        if not register.writable:
            return xm430.ACCESS_ERROR
        if register.address < xm430.EEPROM_END and self.peek(xm430.TORQUE_ENABLE):
            return xm430.ACCESS_ERROR
        if not covered:
            return xm430.DATA_LENGTH_ERROR
        value = xm430.from_bytes(register, staged[register.address:
                                                  register.address + register.size])
        if register is xm430.OPERATING_MODE and value not in xm430.OPERATING_MODES:
            return xm430.DATA_RANGE_ERROR
        if register.low is not None and not register.low <= value <= register.high:
            return xm430.DATA_RANGE_ERROR
        if register is xm430.TORQUE_ENABLE and value and self.peek(xm430.HARDWARE_ERROR_STATUS):
            return xm430.ACCESS_ERROR  # after a shutdown only a reboot enables torque
        if register is xm430.GOAL_CURRENT and abs(value) > self.peek(xm430.CURRENT_LIMIT):
            return xm430.DATA_LIMIT_ERROR
        if register is xm430.GOAL_PWM and abs(value) > self.peek(xm430.PWM_LIMIT):
            return xm430.DATA_LIMIT_ERROR
        if register is xm430.GOAL_VELOCITY and abs(value) > self.peek(xm430.VELOCITY_LIMIT):
            return xm430.DATA_LIMIT_ERROR
        if (register is xm430.GOAL_POSITION
                and self.peek(xm430.OPERATING_MODE) == xm430.POSITION_MODE
                and not (self.peek(xm430.MIN_POSITION_LIMIT) <= value
                         <= self.peek(xm430.MAX_POSITION_LIMIT))):
            return xm430.DATA_LIMIT_ERROR
        return 0

    def _mode_changed(self) -> None:
        """What a new Operating Mode resets (e-Manual, Operating Mode(11)): the profile to
        0, Goal PWM and Goal Current to their limits; Present Position within one turn when
        the mode is position control."""
        self.poke(xm430.PROFILE_VELOCITY, 0)
        self.poke(xm430.PROFILE_ACCELERATION, 0)
        self.poke(xm430.GOAL_PWM, self.peek(xm430.PWM_LIMIT))
        self.poke(xm430.GOAL_CURRENT, self.peek(xm430.CURRENT_LIMIT))
        if self.peek(xm430.OPERATING_MODE) == xm430.POSITION_MODE:
            self._count_within_one_turn()

    def ping_reply(self) -> list[int]:
        """The parameters of a PING's status: model number, firmware version."""
        model = xm430.to_bytes(xm430.MODEL_NUMBER, self.peek(xm430.MODEL_NUMBER))
        return [*model, self.peek(xm430.FIRMWARE_VERSION)]

    @property
    def alert(self) -> int:
        return xm430.ALERT if self.peek(xm430.HARDWARE_ERROR_STATUS) else 0

    def _direct(self, address: int) -> int:
        """The address that `address` stands for: itself, or an Indirect Data's target."""
        n = _indirect_number(address)
        if n is None or not self.indirect:
            return address
        return self.peek(xm430.indirect_address(n))

    # -- faults and boots ---------------------------------------------------------------

    def fault(self, hw_error: int) -> None:
        """A hardware error: its bits in Hardware Error Status, torque off (e-Manual, Shutdown)."""
        self.poke(xm430.HARDWARE_ERROR_STATUS, hw_error)
        self.poke(xm430.TORQUE_ENABLE, 0)

    def power_cycle(self, boot_s: float = BOOT_S) -> None:
        """Power off and on: RAM to its initial values (torque off, indirect addresses
        their own, hardware error cleared), EEPROM kept, Present Position counted again
        within one turn (0 to 4095, plus Homing Offset); no answer for `boot_s`."""
        self.advance()
        self._count_within_one_turn()
        self._ram_defaults()
        self.booting_until = time.monotonic() + boot_s
        self.boots += 1

    def _count_within_one_turn(self) -> None:
        """Present Position from here on within one turn, 0 to 4095, plus Homing Offset."""
        horn = round(self.horn_ticks)
        self._turn_base = -(horn // xm430.TICKS_PER_TURN) * xm430.TICKS_PER_TURN

    def factory_reset(self, keep: Iterable[xm430.Register]) -> None:
        """Every register back to its initial value but `keep` (e-Manual, Factory Reset)."""
        kept = [(r, self.peek(r)) for r in keep]
        for register in xm430.REGISTERS:
            if register.initial is not None and register.writable:
                self.poke(register, register.initial)
        self.poke(xm430.ID, 1)
        for register, value in kept:
            self.poke(register, value)
        self.power_cycle()

    def _ram_defaults(self) -> None:
        for register in xm430.REGISTERS:
            if register.address >= xm430.EEPROM_END and register.initial is not None:
                self.poke(register, register.initial)
        for n in range(1, 2 * xm430.INDIRECT_COUNT + 1):
            self.poke(xm430.indirect_address(n), xm430.indirect_data(n).address)
            self.poke(xm430.indirect_data(n), 0)
        self.poke(xm430.GOAL_PWM, self.peek(xm430.PWM_LIMIT))
        self.poke(xm430.GOAL_CURRENT, self.peek(xm430.CURRENT_LIMIT))
        self.poke(xm430.PRESENT_POSITION, self.present_ticks)
        self.poke(xm430.GOAL_POSITION, self.present_ticks)
        self.poke(xm430.PRESENT_TEMPERATURE, round(self.temperature_c))

    # -- motion -----------------------------------------------------------------------

    def advance(self) -> None:
        """Turn the horn toward Goal Position for the time since the last call, on the
        trapezoidal profile of Profile Velocity and Profile Acceleration (0: the Velocity
        Limit, and no ramp)."""
        now = time.monotonic()
        elapsed_s, self._moved_at = now - self._moved_at, now
        torque = self.peek(xm430.TORQUE_ENABLE) == 1
        if not torque:
            self.velocity_tps = 0.0
        elif elapsed_s > 0:
            gap = self.peek(xm430.GOAL_POSITION) - self.present_ticks
            max_speed = self._ticks_per_s(self.peek(xm430.PROFILE_VELOCITY)
                                          or self.peek(xm430.VELOCITY_LIMIT))
            acceleration = self.peek(xm430.PROFILE_ACCELERATION)
            if acceleration:
                self.velocity_tps = float(profile_speed(
                    gap, self.velocity_tps, self._ticks_per_s(acceleration * ACCELERATION_UNIT),
                    max_speed, elapsed_s))
            else:
                self.velocity_tps = math.copysign(min(max_speed, abs(gap) / elapsed_s), gap)
            step = self.velocity_tps * elapsed_s
            if abs(step) >= abs(gap):  # arrived
                step, self.velocity_tps = gap, 0.0
            self.horn_ticks += step
            moving = abs(self.peek(xm430.GOAL_POSITION) - self.present_ticks) > \
                self.peek(xm430.MOVING_THRESHOLD)
            self.poke(xm430.MOVING, int(moving))
        current = self.current_ma if torque else 0.0
        self.poke(xm430.PRESENT_CURRENT, round(current / xm430.CURRENT_UNIT_MA))
        self.poke(xm430.PRESENT_POSITION, self.present_ticks)
        self.poke(xm430.PRESENT_TEMPERATURE, round(self.temperature_c))
        self.poke(xm430.REALTIME_TICK, round(now * 1000) % 32768)

    @staticmethod
    def _ticks_per_s(rpm_units: float) -> float:
        """Ticks per second of a velocity in units of 0.229 rev/min."""
        return rpm_units * xm430.PROFILE_VELOCITY_UNIT_RPM / 60.0 * xm430.TICKS_PER_TURN


def _indirect_number(address: int) -> int | None:
    """n when `address` is Indirect Data n, else None."""
    for first, base in ((xm430.INDIRECT_DATA_1, 1), (xm430.INDIRECT_DATA_29, 29)):
        if 0 <= address - first.address < xm430.INDIRECT_COUNT:
            return base + address - first.address
    return None


def _indirect(address: int) -> xm430.Register | None:
    """The Indirect Address or Data register holding byte `address`, if any."""
    if (n := _indirect_number(address)) is not None:
        return xm430.indirect_data(n)
    for first, base in ((xm430.INDIRECT_ADDRESS_1, 1), (xm430.INDIRECT_ADDRESS_29, 29)):
        offset = address - first.address
        if 0 <= offset < 2 * xm430.INDIRECT_COUNT:
            return xm430.indirect_address(base + offset // 2)
    return None


@dataclass(frozen=True)
class Reply:
    """A status packet and the servo whose Return Delay Time precedes it (None: it
    follows the previous status at once)."""

    data: bytes
    servo: Servo | None


class DynamixelBus:
    """Servos on one pty, answered by a thread, at wire speed. Use as a context manager,
    or close(). Hold `lock` to look at or change servos while the bus runs.

    Packets: FF FF FD 00, ID, length, instruction, parameters, CRC-16 (polynomial 0x8005);
    byte stuffing FF FF FD -> FF FF FD FD; PING, READ, WRITE, FACTORY RESET, REBOOT, SYNC
    READ, FAST SYNC READ and SYNC WRITE, broadcast ID 0xFE; status packets with the Alert
    bit while a hardware error stands; Status Return Level. The wire is timed: a servo
    hears only at its Baud Rate (the rate the program set on the port must match), every
    byte takes 10 bit times, a status comes Return Delay Time after its instruction, and
    the statuses of a SYNC READ follow one another. Faults to rehearse: `silent` servos,
    packets lost on the wire (`drop`), statuses that come late (`delay`), hardware errors
    (`Servo.fault`), reboots."""

    def __init__(self, servos: Iterable[Servo], *, timed: bool = True) -> None:
        self.servos = {s.id: s for s in servos}
        self.timed = timed
        """Whether packets take their wire time (False: answer at once)."""
        self.lock = threading.Lock()
        self.instructions: list[tuple[int, int]] = []
        """(ID, instruction) of every packet received, in order."""
        self.bytes_received = 0
        self.bytes_sent = 0
        self.packets: Counter[int] = Counter()
        """Packets received per instruction."""
        self.wire_bytes: Counter[int] = Counter()
        """Bytes on the wire per instruction: its packets and the statuses answering them."""
        self.wire_s: Counter[int] = Counter()
        """Seconds of wire time per instruction, from a packet's first byte to its last
        status's last byte."""
        self.dropped_at: list[float] = []
        """When each packet `drop` corrupted came (monotonic time)."""
        self._drops: Counter[int] = Counter()
        self._delays: Counter[int] = Counter()
        self._delay_s: dict[int, float] = {}
        self._delay_after: Counter[int] = Counter()
        self._bus_free_at = 0.0
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # kept open: the master reads EIO while no slave is open
        self.port = os.ttyname(self._slave)
        self._wake_r, self._wake_w = os.pipe()
        self._closing = False
        self._thread = threading.Thread(target=self._serve, name="dynamixel-bus", daemon=True)
        self._thread.start()

    def __enter__(self) -> DynamixelBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._closing = True
        os.write(self._wake_w, b"x")
        self._thread.join(5)
        for fd in (self._master, self._slave, self._wake_r, self._wake_w):
            os.close(fd)

    def delay(self, instruction: int, seconds: float, count: int = 1, after: int = 0) -> None:
        """Hold the statuses of `count` packets of `instruction`, after the next `after`
        of them, `seconds` longer (past the SDK's wait, they come late, as behind a slow USB
        interface)."""
        with self.lock:
            self._delays[instruction] = count
            self._delay_after[instruction] = after
            self._delay_s[instruction] = seconds

    def drop(self, instruction: int, count: int = 1) -> None:
        """Corrupt the next `count` packets of `instruction` on the wire: their CRC fails."""
        with self.lock:
            self._drops[instruction] += count

    @property
    def port_baudrate(self) -> int | None:
        """The rate the program set on the port, None if no servo could take it."""
        return PORT_SPEEDS.get(termios.tcgetattr(self._slave)[4])

    def _serve(self) -> None:
        buffer = bytearray()
        while not self._closing:
            ready, _, _ = select.select([self._master, self._wake_r], [], [])
            if self._master not in ready:
                continue
            buffer += os.read(self._master, 4096)
            heard_at = time.monotonic()
            while (found := self._take_packet(buffer)) is not None:
                self._exchange(found, heard_at)

    def _exchange(self, found: tuple[bytes, int, int, bytes, bool], heard_at: float) -> None:
        """Answer one instruction packet, each status at its time on the wire."""
        raw, dxl_id, instruction, params, crc_ok = found
        baud = self.port_baudrate
        byte_s = BITS_PER_BYTE / baud if baud and self.timed else 0.0
        with self.lock:
            self.bytes_received += len(raw)
            self.packets[instruction] += 1
            self.instructions.append((dxl_id, instruction))
            if crc_ok and self._drops[instruction]:
                self._drops[instruction] -= 1
                self.dropped_at.append(heard_at)
                crc_ok = False
            replies = self._answer(dxl_id, instruction, params, crc_ok, baud)
            self.wire_bytes[instruction] += len(raw) + sum(len(r.data) for r in replies)
            late_s = 0.0
            if replies and self._delay_after[instruction]:
                self._delay_after[instruction] -= 1
            elif replies and self._delays[instruction]:
                self._delays[instruction] -= 1
                late_s = self._delay_s[instruction]
        begin = max(heard_at, self._bus_free_at)
        at = begin + len(raw) * byte_s + late_s
        for reply in replies:
            if reply.servo is not None and self.timed:
                at += reply.servo.peek(xm430.RETURN_DELAY_TIME) * xm430.RETURN_DELAY_UNIT_S
            at += len(reply.data) * byte_s
            if (wait_s := at - time.monotonic()) > 0:
                time.sleep(wait_s)
            os.write(self._master, reply.data)
            self.bytes_sent += len(reply.data)
        self._bus_free_at = at
        with self.lock:
            self.wire_s[instruction] += at - begin

    @staticmethod
    def _take_packet(buffer: bytearray) -> tuple[bytes, int, int, bytes, bool] | None:
        """(raw bytes, ID, instruction, parameters, CRC ok) of the first whole packet in
        `buffer`, which loses it and any garbage before it; None while none is whole."""
        start = buffer.find(HEADER)
        if start < 0:
            del buffer[:max(len(buffer) - 3, 0)]
            return None
        del buffer[:start]
        if len(buffer) < 7:
            return None
        total = 7 + int.from_bytes(buffer[5:7], "little")
        if total > MAX_PACKET:  # a corrupt length: look for the next header
            del buffer[:1]
            return DynamixelBus._take_packet(buffer)
        if len(buffer) < total:
            return None
        raw = bytes(buffer[:total])
        del buffer[:total]
        body = unstuff(raw[7:-2])
        crc_ok = crc16(raw[:-2]) == int.from_bytes(raw[-2:], "little")
        return raw, raw[4], body[0] if body else 0, body[1:], crc_ok

    def _answer(self, dxl_id: int, instruction: int, params: bytes, crc_ok: bool,
                baud: int | None) -> list[Reply]:
        """The status packets that answer one instruction packet, in the order sent.
        A packet whose CRC fails is dropped unanswered, as ROBOTIS's own Protocol 2.0
        device code does (the e-Manual names a CRC Error but not when it is sent)."""
        listening = {i: s for i, s in self.servos.items() if self._hears(s, baud)}
        if not crc_ok:
            return []
        broadcast = dxl_id == BROADCAST_ID
        if instruction == PING:
            targets = listening.values() if broadcast else _one(listening, dxl_id)
            return [self._status(s, 0, s.ping_reply()) for s in targets]
        if instruction == SYNC_WRITE and broadcast and len(params) >= 4:
            address, length = _word(params, 0), _word(params, 2)
            for at in range(4, len(params) - length, length + 1):
                if (target := listening.get(params[at])) is not None:
                    target.write(address, params[at + 1:at + 1 + length])
            return []
        if instruction in (SYNC_READ, FAST_SYNC_READ) and broadcast and len(params) >= 4:
            address, length = _word(params, 0), _word(params, 2)
            asked = [listening[i] for i in params[4:] if i in listening]
            readers = [s for s in asked if s.peek(xm430.STATUS_RETURN_LEVEL) >= 1]
            if instruction == SYNC_READ:
                return [self._status(s, *s.read(address, length)) for s in readers]
            if not readers or not all(s.fast_sync_read for s in readers):
                return []
            parts = [(e | s.alert, s.id, data) for s in readers
                     for e, data in [s.read(address, length)]]
            return [Reply(fast_sync_read_status(parts), readers[0])]
        targets = list(listening.values()) if broadcast else _one(listening, dxl_id)
        replies = [reply for servo in targets
                   if (reply := self._execute(servo, instruction, params)) is not None]
        return [] if broadcast else replies  # a broadcast READ or WRITE gets no status

    def _execute(self, servo: Servo, instruction: int, params: bytes) -> Reply | None:
        """Carry out a READ, WRITE, REBOOT or FACTORY RESET on one servo; its status, if
        its Status Return Level sends one."""
        level = servo.peek(xm430.STATUS_RETURN_LEVEL)
        if instruction == READ and len(params) == 4:
            error, data = servo.read(_word(params, 0), _word(params, 2))
            return self._status(servo, error, data) if level >= 1 else None
        if instruction == WRITE and len(params) >= 3:
            reply = self._status(servo, servo.write(_word(params, 0), params[2:]))
        elif instruction == REBOOT:
            reply = self._status(servo, 0)
            servo.power_cycle()
        elif instruction == FACTORY_RESET and len(params) == 1 and params[0] in FACTORY_RESET_KEEP:
            reply = self._status(servo, 0)
            servo.factory_reset(FACTORY_RESET_KEEP[params[0]])
        else:
            reply = self._status(servo, xm430.INSTRUCTION_ERROR)
        return reply if level >= 2 else None

    @staticmethod
    def _hears(servo: Servo, baud: int | None) -> bool:
        return (not servo.silent and time.monotonic() >= servo.booting_until
                and xm430.BAUD_RATES[servo.peek(xm430.BAUD_RATE)] == baud)

    @staticmethod
    def _status(servo: Servo, error: int, data: Iterable[int] = b"") -> Reply:
        return Reply(packet(servo.id, STATUS, bytes([error | servo.alert, *data])), servo)


def _one(servos: dict[int, Servo], dxl_id: int) -> list[Servo]:
    return [servos[dxl_id]] if dxl_id in servos else []


def _word(params: bytes, at: int) -> int:
    return int.from_bytes(params[at:at + 2], "little")
