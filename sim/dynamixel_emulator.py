"""Virtual XM430-W210 servos on a pseudo-terminal, speaking Dynamixel Protocol 2.0.

The driver, or any Protocol 2.0 program, opens `bus.port` (the slave side of a pty)
as it would /dev/ttyUSB0; the emulator answers on the master side. After the ROBOTIS
e-Manual, Protocol 2.0: instruction packets FF FF FD 00, ID, length, instruction,
parameters, CRC-16 (polynomial 0x8005); byte stuffing FF FF FD -> FF FF FD FD; PING,
READ, WRITE, SYNC_READ and SYNC_WRITE, broadcast ID 0xFE; status packets with the
Alert bit while a hardware error stands. Each servo has its control table
(drivers.xm430), with indirect addressing, the EEPROM lock under torque, and a
hardware error that clears Torque Enable. With torque on, Present Position moves
toward Goal Position at the Profile Velocity (no acceleration ramp: sim.servo_model
models the profile; this is about the bus).
"""

from __future__ import annotations

import os
import select
import threading
import time
import tty
from collections.abc import Iterable

from drivers import xm430

HEADER = bytes([0xFF, 0xFF, 0xFD, 0x00])
BROADCAST_ID = 0xFE
STATUS = 0x55
PING, READ, WRITE, SYNC_READ, SYNC_WRITE = 0x01, 0x02, 0x03, 0x82, 0x83
TABLE_SIZE = 256
"""Addresses emulated: all the XM430's below 256."""
MAX_PACKET = 1024
"""Longest packet taken; a longer length field is corruption."""
FIRMWARE = 45
READ_ONLY = {
    *range(0, 7),  # model number, model information, firmware version
    69, 70,  # registered instruction, hardware error status
    *range(120, 148),  # realtime tick .. backup ready
}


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


class Servo:
    """One virtual XM430-W210: its control table and its motion."""

    def __init__(self, dxl_id: int, *, position_ticks: int = 0, model: int = xm430.MODEL_XM430_W210,
                 temperature_c: int = 30) -> None:
        self.id = dxl_id
        self.table = bytearray(TABLE_SIZE)
        self.silent = False
        """A servo that answers nothing, as one unplugged or unpowered."""
        self.poke(xm430.MODEL_NUMBER, model)
        self.poke(xm430.FIRMWARE_VERSION, FIRMWARE)
        self.poke(xm430.ID, dxl_id)
        self.poke(xm430.BAUD_RATE, 1)  # 57600
        self.poke(xm430.OPERATING_MODE, xm430.POSITION_MODE)
        self.poke(xm430.CURRENT_LIMIT, xm430.CURRENT_LIMIT_MAX)
        self.poke(xm430.PRESENT_POSITION, position_ticks)
        self.poke(xm430.GOAL_POSITION, position_ticks)
        self.poke(xm430.PRESENT_TEMPERATURE, temperature_c)
        for n in range(xm430.INDIRECT_COUNT):
            indirect = xm430.indirect_address(n + 1)
            self.poke(indirect, xm430.INDIRECT_DATA_1.address + n)
        self._moved_at = time.monotonic()

    def peek(self, register: xm430.Register) -> int:
        """The register's value, as the servo holds it."""
        raw = self.table[register.address:register.address + register.size]
        return xm430.from_bytes(register, raw)

    def poke(self, register: xm430.Register, value: int) -> None:
        """Set a register from the servo's side (read-only ones included)."""
        self.table[register.address:register.address + register.size] = bytes(
            xm430.to_bytes(register, value))

    def fault(self, hw_error: int) -> None:
        """A hardware error: its bits in Hardware Error Status, torque off (e-Manual, Shutdown)."""
        self.poke(xm430.HARDWARE_ERROR_STATUS, hw_error)
        self.poke(xm430.TORQUE_ENABLE, 0)

    def read(self, address: int, length: int) -> tuple[int, bytes]:
        """(error, data) of a READ of `length` bytes from `address`."""
        self._move()
        sources = [self._direct(a) for a in range(address, address + length)]
        if any(a >= TABLE_SIZE for a in sources):
            return xm430.ACCESS_ERROR, b""
        return 0, bytes(self.table[a] for a in sources)

    def write(self, address: int, data: bytes) -> int:
        """The error of a WRITE of `data` at `address`; nothing is written on an error."""
        self._move()
        targets = [self._direct(a) for a in range(address, address + len(data))]
        torque_on = self.peek(xm430.TORQUE_ENABLE) == 1
        if (any(a >= TABLE_SIZE or a in READ_ONLY for a in targets)
                or (torque_on and any(a < xm430.EEPROM_END for a in targets))):
            return xm430.ACCESS_ERROR
        if (xm430.TORQUE_ENABLE.address in targets and self.peek(xm430.HARDWARE_ERROR_STATUS)
                and data[targets.index(xm430.TORQUE_ENABLE.address)]):
            return xm430.ACCESS_ERROR  # after a shutdown only a reboot enables torque
        for target, byte in zip(targets, data, strict=True):
            self.table[target] = byte
        return 0

    def ping_reply(self) -> list[int]:
        """The parameters of a PING's status: model number, firmware version."""
        model = xm430.to_bytes(xm430.MODEL_NUMBER, self.peek(xm430.MODEL_NUMBER))
        return [*model, self.peek(xm430.FIRMWARE_VERSION)]

    @property
    def alert(self) -> int:
        return xm430.ALERT if self.peek(xm430.HARDWARE_ERROR_STATUS) else 0

    def _direct(self, address: int) -> int:
        """The address that `address` stands for: itself, or an Indirect Data's target."""
        n = address - xm430.INDIRECT_DATA_1.address
        if 0 <= n < xm430.INDIRECT_COUNT:
            at = xm430.INDIRECT_ADDRESS_1.address + 2 * n
            return int.from_bytes(self.table[at:at + 2], "little")
        return address

    def _move(self) -> None:
        now = time.monotonic()
        elapsed_s, self._moved_at = now - self._moved_at, now
        if self.peek(xm430.TORQUE_ENABLE) != 1:
            return
        present, goal = self.peek(xm430.PRESENT_POSITION), self.peek(xm430.GOAL_POSITION)
        velocity = self.peek(xm430.PROFILE_VELOCITY)
        if velocity == 0:
            self.poke(xm430.PRESENT_POSITION, goal)
            return
        ticks_per_s = velocity * xm430.PROFILE_VELOCITY_UNIT_RPM / 60.0 * 4096
        step = min(abs(goal - present), int(ticks_per_s * elapsed_s) or 1)
        self.poke(xm430.PRESENT_POSITION, present + step * ((goal > present) - (goal < present)))


class DynamixelBus:
    """Servos on one pty, answered by a thread. Use as a context manager, or close()."""

    def __init__(self, servos: Iterable[Servo]) -> None:
        self.servos = {s.id: s for s in servos}
        self.instructions: list[tuple[int, int]] = []
        """(ID, instruction) of every packet received, in order."""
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

    def _serve(self) -> None:
        buffer = bytearray()
        while not self._closing:
            ready, _, _ = select.select([self._master, self._wake_r], [], [])
            if self._master not in ready:
                continue
            buffer += os.read(self._master, 4096)
            while (found := self._take_packet(buffer)) is not None:
                for reply in self._answer(*found):
                    os.write(self._master, reply)

    @staticmethod
    def _take_packet(buffer: bytearray) -> tuple[int, int, bytes, bool] | None:
        """(ID, instruction, parameters, CRC ok) of the first whole packet in `buffer`,
        which loses it and any garbage before it; None while no whole packet is there."""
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
        return raw[4], body[0] if body else 0, body[1:], crc_ok

    def _answer(self, dxl_id: int, instruction: int, params: bytes, crc_ok: bool) -> list[bytes]:
        """The status packets that answer one instruction packet, in the order sent."""
        self.instructions.append((dxl_id, instruction))
        servo = self.servos.get(dxl_id)
        if servo is not None and servo.silent:
            return []
        if not crc_ok:
            return [self._status(servo, xm430.CRC_ERROR)] if servo else []
        if instruction == PING:
            targets = self._live(self.servos) if dxl_id == BROADCAST_ID else self._live([dxl_id])
            return [self._status(s, 0, s.ping_reply()) for s in targets]
        if instruction == SYNC_WRITE:
            address, length = _word(params, 0), _word(params, 2)
            for at in range(4, len(params) - length, length + 1):
                if (target := self.servos.get(params[at])) is not None:
                    target.write(address, params[at + 1:at + 1 + length])
            return []
        if instruction == SYNC_READ:
            address, length = _word(params, 0), _word(params, 2)
            return [self._status(s, *s.read(address, length)) for s in self._live(params[4:])]
        if servo is None:
            return []
        if instruction == READ and len(params) == 4:
            return [self._status(servo, *servo.read(_word(params, 0), _word(params, 2)))]
        if instruction == WRITE and len(params) >= 3:
            return [self._status(servo, servo.write(_word(params, 0), params[2:]))]
        return [self._status(servo, xm430.INSTRUCTION_ERROR)]

    def _live(self, ids: Iterable[int]) -> list[Servo]:
        return [s for i in ids if (s := self.servos.get(i)) is not None and not s.silent]

    @staticmethod
    def _status(servo: Servo, error: int, data: Iterable[int] = b"") -> bytes:
        return packet(servo.id, STATUS, bytes([error | servo.alert, *data]))


def _word(params: bytes, at: int) -> int:
    return int.from_bytes(params[at:at + 2], "little")
