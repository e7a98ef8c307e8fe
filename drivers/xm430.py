"""The Dynamixel XM430-W210-R control table, Protocol 2.0, one named constant per register.

After the ROBOTIS e-Manual, XM430-W210-T/R page, "Control Table of EEPROM Area" and
"Control Table of RAM Area". Values are little-endian; a `signed` register holds a
two's complement number. Addresses below `EEPROM_END` can only be written while
Torque Enable is 0 ("Control Table Description"); they are kept in flash, so a driver
writes them only when they differ.
"""

from __future__ import annotations

from typing import NamedTuple

MODEL_XM430_W210 = 1030
"""Model Number of the XM430-W210 (e-Manual, Model Number(0) and Protocol 2.0, Ping)."""


class Register(NamedTuple):
    name: str
    address: int
    size: int
    """Bytes."""
    signed: bool = False


# EEPROM area
MODEL_NUMBER = Register("Model Number", 0, 2)
FIRMWARE_VERSION = Register("Firmware Version", 6, 1)
ID = Register("ID", 7, 1)
BAUD_RATE = Register("Baud Rate", 8, 1)
RETURN_DELAY_TIME = Register("Return Delay Time", 9, 1)
"""2 us per unit; 250 (0.5 ms) from the factory."""
DRIVE_MODE = Register("Drive Mode", 10, 1)
"""Bit 0 reverses the direction of rotation; bit 2 (TIME_BASED_PROFILE) makes Profile
Velocity and Acceleration times in ms instead of velocities (e-Manual, Drive Mode(10))."""
TIME_BASED_PROFILE = 0x04
OPERATING_MODE = Register("Operating Mode", 11, 1)
CURRENT_LIMIT = Register("Current Limit", 38, 2)
"""CURRENT_UNIT_MA per unit, 0 to CURRENT_LIMIT_MAX; used in current and current-based
position control modes only (e-Manual, Current Limit(38))."""
EEPROM_END = 64

# RAM area
TORQUE_ENABLE = Register("Torque Enable", 64, 1)
HARDWARE_ERROR_STATUS = Register("Hardware Error Status", 70, 1)
GOAL_CURRENT = Register("Goal Current", 102, 2, signed=True)
PROFILE_ACCELERATION = Register("Profile Acceleration", 108, 4)
"""PROFILE_ACCELERATION_UNIT_RPM2 per unit; 0 is an infinite acceleration."""
PROFILE_VELOCITY = Register("Profile Velocity", 112, 4)
"""PROFILE_VELOCITY_UNIT_RPM per unit; 0 is an infinite velocity."""
GOAL_POSITION = Register("Goal Position", 116, 4, signed=True)
"""1 pulse (tick) per unit; -256 to 256 revolutions in the multi-turn modes."""
PRESENT_CURRENT = Register("Present Current", 126, 2, signed=True)
PRESENT_POSITION = Register("Present Position", 132, 4, signed=True)
PRESENT_TEMPERATURE = Register("Present Temperature", 146, 1)
"""1 degree C per unit."""
INDIRECT_ADDRESS_1 = Register("Indirect Address 1", 168, 2)
"""Indirect Address n is at 168 + 2 (n - 1), n = 1..28; it names the address that
Indirect Data n stands for (e-Manual, Indirect Address, Indirect Data)."""
INDIRECT_DATA_1 = Register("Indirect Data 1", 224, 1)
"""Indirect Data n is at 224 + (n - 1)."""
INDIRECT_COUNT = 28
"""Indirect Address and Data pairs below address 256 (29 to 56 lie beyond 578)."""

# Operating Mode(11) values
POSITION_MODE = 3
EXTENDED_POSITION_MODE = 4
"""Multi-turn position control, -256 to 256 revolutions."""
CURRENT_BASED_POSITION_MODE = 5
"""Multi-turn position control with the current limited to Goal Current(102)."""

# Units
CURRENT_UNIT_MA = 2.69
CURRENT_LIMIT_MAX = 1193
PROFILE_VELOCITY_UNIT_RPM = 0.229
PROFILE_ACCELERATION_UNIT_RPM2 = 214.577
PROFILE_MAX = 32767

# Hardware Error Status(70) bits (e-Manual, Shutdown(63)); any of them clears Torque Enable
INPUT_VOLTAGE_ERROR = 0x01
OVERHEATING_ERROR = 0x04
MOTOR_ENCODER_ERROR = 0x08
ELECTRICAL_SHOCK_ERROR = 0x10
OVERLOAD_ERROR = 0x20

# Status packet Error field (e-Manual, Protocol 2.0, Status Packet)
ALERT = 0x80
"""Set in every status packet while Hardware Error Status is not 0."""
INSTRUCTION_ERROR = 0x02
CRC_ERROR = 0x03
ACCESS_ERROR = 0x07


def to_bytes(register: Register, value: int) -> list[int]:
    """`value` as the register's little-endian bytes."""
    return list(int(value).to_bytes(register.size, "little", signed=register.signed))


def from_bytes(register: Register, data: bytes | list[int]) -> int:
    """The register's value from its little-endian bytes; the inverse of `to_bytes`."""
    return int.from_bytes(bytes(data), "little", signed=register.signed)


def from_unsigned(register: Register, raw: int) -> int:
    """The register's value from the unsigned number the SDK returns."""
    if register.signed and raw >= 1 << (8 * register.size - 1):
        return raw - (1 << (8 * register.size))
    return raw


def units(value: float, unit: float, maximum: int) -> int:
    """`value` in register units of `unit` each, rounded and clipped to [0, maximum]."""
    return min(max(round(value / unit), 0), maximum)


def indirect_address(n: int) -> Register:
    """Indirect Address n, n = 1..INDIRECT_COUNT."""
    return Register(f"Indirect Address {n}", INDIRECT_ADDRESS_1.address + 2 * (n - 1), 2)
