"""The Dynamixel XM430-W210-R control table, Protocol 2.0, one named constant per register:
address, size, access, initial value and range of each, after the ROBOTIS e-Manual,
XM430-W210-T/R page, "Control Table of EEPROM Area" and "Control Table of RAM Area"."""

from __future__ import annotations

from typing import NamedTuple

MODEL_XM430_W210 = 1030
"""Model Number of the XM430-W210 (e-Manual, Model Number(0) and Protocol 2.0, Ping)."""
FAST_SYNC_READ_FIRMWARE = 45
"""The first firmware version that answers Fast Sync Read (e-Manual, Protocol 2.0,
Fast Sync Read: "X series firmware v45 or above")."""
TICKS_PER_TURN = 4096
"""Pulses of Present Position per revolution (0.088 degrees each)."""


class Register(NamedTuple):
    """One register of the control table. Values are little-endian; a `signed` register
    holds a two's complement number."""

    name: str
    address: int
    size: int
    """Bytes."""
    signed: bool = False
    initial: int | None = None
    """Value at power-on and after a reboot (EEPROM: as shipped); None where the
    e-Manual gives none (it follows from other registers, or is measured)."""
    low: int | None = None
    high: int | None = None
    """The range a WRITE may set; None: read-only, or any value of its size."""
    writable: bool = True


def _r(name: str, address: int, size: int, initial: int | None = None,
       low: int | None = None, high: int | None = None, *, signed: bool = False) -> Register:
    return Register(name, address, size, signed, initial, low, high)


def _ro(name: str, address: int, size: int, initial: int | None = None, *,
        signed: bool = False) -> Register:
    return Register(name, address, size, signed, initial, writable=False)


# EEPROM area
MODEL_NUMBER = _ro("Model Number", 0, 2, MODEL_XM430_W210)
MODEL_INFORMATION = _ro("Model Information", 2, 4, 0)
FIRMWARE_VERSION = _ro("Firmware Version", 6, 1)
ID = _r("ID", 7, 1, 1, 0, 252)
BAUD_RATE = _r("Baud Rate", 8, 1, 1, 0, 7)
"""Index into BAUD_RATES; 1 (57600 bps) from the factory."""
RETURN_DELAY_TIME = _r("Return Delay Time", 9, 1, 250, 0, 254)
"""RETURN_DELAY_UNIT_S per unit between an instruction and its status; 250 (0.5 ms)
from the factory."""
DRIVE_MODE = _r("Drive Mode", 10, 1, 0, 0, 255)
"""Bit 0 reverses the direction of rotation; bit 2 (TIME_BASED_PROFILE) makes Profile
Velocity and Acceleration times in ms instead of velocities (e-Manual, Drive Mode(10))."""
TIME_BASED_PROFILE = 0x04
OPERATING_MODE = _r("Operating Mode", 11, 1, 3, 0, 16)
SECONDARY_ID = _r("Secondary ID", 12, 1, 255, 0, 255)
PROTOCOL_TYPE = _r("Protocol Type", 13, 1, 2, 1, 2)
HOMING_OFFSET = _r("Homing Offset", 20, 4, 0, -1_044_479, 1_044_479, signed=True)
"""Present Position = actual position + Homing Offset (e-Manual, Homing Offset(20)):
the one place a servo keeps a zero across power cycles."""
MOVING_THRESHOLD = _r("Moving Threshold", 24, 4, 10, 0, 1023)
TEMPERATURE_LIMIT = _r("Temperature Limit", 31, 1, 80, 0, 100)
MAX_VOLTAGE_LIMIT = _r("Max Voltage Limit", 32, 2, 160, 95, 160)
MIN_VOLTAGE_LIMIT = _r("Min Voltage Limit", 34, 2, 95, 95, 160)
PWM_LIMIT = _r("PWM Limit", 36, 2, 885, 0, 885)
CURRENT_LIMIT = _r("Current Limit", 38, 2, 1193, 0, 1193)
"""CURRENT_UNIT_MA per unit; used in current and current-based position control modes
only (e-Manual, Current Limit(38))."""
VELOCITY_LIMIT = _r("Velocity Limit", 44, 4, 330, 0, 1023)
MAX_POSITION_LIMIT = _r("Max Position Limit", 48, 4, 4095, 0, 4095)
MIN_POSITION_LIMIT = _r("Min Position Limit", 52, 4, 0, 0, 4095)
STARTUP_CONFIGURATION = _r("Startup Configuration", 60, 1, 0, 0, 3)
SHUTDOWN = _r("Shutdown", 63, 1, 52, 0, 255)
EEPROM_END = 64
"""Addresses below it can only be written while Torque Enable is 0 (e-Manual, "Control
Table Description"); they are kept in flash, so a driver writes them only when they differ.
RAM registers, from here on, take their initial values at power-on and at a reboot."""

# RAM area
TORQUE_ENABLE = _r("Torque Enable", 64, 1, 0, 0, 1)
LED = _r("LED", 65, 1, 0, 0, 1)
STATUS_RETURN_LEVEL = _r("Status Return Level", 68, 1, 2, 0, 2)
"""0: a status to PING only; 1: to PING and READ; 2: to every instruction."""
REGISTERED_INSTRUCTION = _ro("Registered Instruction", 69, 1, 0)
HARDWARE_ERROR_STATUS = _ro("Hardware Error Status", 70, 1, 0)
VELOCITY_I_GAIN = _r("Velocity I Gain", 76, 2, 1920, 0, 16383)
VELOCITY_P_GAIN = _r("Velocity P Gain", 78, 2, 100, 0, 16383)
POSITION_D_GAIN = _r("Position D Gain", 80, 2, 0, 0, 16383)
POSITION_I_GAIN = _r("Position I Gain", 82, 2, 0, 0, 16383)
POSITION_P_GAIN = _r("Position P Gain", 84, 2, 800, 0, 16383)
FEEDFORWARD_2ND_GAIN = _r("Feedforward 2nd Gain", 88, 2, 0, 0, 16383)
FEEDFORWARD_1ST_GAIN = _r("Feedforward 1st Gain", 90, 2, 0, 0, 16383)
BUS_WATCHDOG = _r("Bus Watchdog", 98, 1, 0, 0, 127)
GOAL_PWM = _r("Goal PWM", 100, 2, None, signed=True)
"""-PWM Limit to PWM Limit; PWM Limit at power-on."""
GOAL_CURRENT = _r("Goal Current", 102, 2, None, signed=True)
"""-Current Limit to Current Limit; Current Limit at power-on."""
GOAL_VELOCITY = _r("Goal Velocity", 104, 4, 0, signed=True)
"""-Velocity Limit to Velocity Limit."""
PROFILE_ACCELERATION = _r("Profile Acceleration", 108, 4, 0, 0, 32767)
"""PROFILE_ACCELERATION_UNIT_RPM2 per unit; 0 is an infinite acceleration."""
PROFILE_VELOCITY = _r("Profile Velocity", 112, 4, 0, 0, 32767)
"""PROFILE_VELOCITY_UNIT_RPM per unit; 0 is an infinite velocity (up to the Velocity Limit)."""
GOAL_POSITION = _r("Goal Position", 116, 4, None, -1_048_575, 1_048_575, signed=True)
"""1 pulse (tick) per unit; -256 to 256 revolutions in the multi-turn modes, Min to Max
Position Limit in position mode; Present Position at power-on."""
REALTIME_TICK = _ro("Realtime Tick", 120, 2, 0)
MOVING = _ro("Moving", 122, 1, 0)
MOVING_STATUS = _ro("Moving Status", 123, 1, 0)
PRESENT_PWM = _ro("Present PWM", 124, 2, 0, signed=True)
PRESENT_CURRENT = _ro("Present Current", 126, 2, 0, signed=True)
PRESENT_VELOCITY = _ro("Present Velocity", 128, 4, 0, signed=True)
PRESENT_POSITION = _ro("Present Position", 132, 4, None, signed=True)
VELOCITY_TRAJECTORY = _ro("Velocity Trajectory", 136, 4, 0, signed=True)
POSITION_TRAJECTORY = _ro("Position Trajectory", 140, 4, 0, signed=True)
PRESENT_INPUT_VOLTAGE = _ro("Present Input Voltage", 144, 2, 120)
"""0.1 V per unit."""
PRESENT_TEMPERATURE = _ro("Present Temperature", 146, 1, None)
"""1 degree C per unit."""
BACKUP_READY = _ro("Backup Ready", 147, 1, 0)
INDIRECT_ADDRESS_1 = _r("Indirect Address 1", 168, 2, 224, 64, 661)
"""Indirect Address n is at 168 + 2 (n - 1), n = 1..28; it names the address that
Indirect Data n stands for, initially Indirect Data n's own (e-Manual, Indirect Address)."""
INDIRECT_DATA_1 = _r("Indirect Data 1", 224, 1, 0, 0, 255)
"""Indirect Data n is at 224 + (n - 1)."""
INDIRECT_COUNT = 28
"""Indirect Address and Data pairs below address 256 (29 to 56 lie at 578 and 634)."""
INDIRECT_ADDRESS_29 = _r("Indirect Address 29", 578, 2, 634, 64, 661)
INDIRECT_DATA_29 = _r("Indirect Data 29", 634, 1, 0, 0, 255)
TABLE_END = 662
"""One past the last address of the control table (Indirect Data 56)."""

# Operating Mode(11) values
CURRENT_MODE = 0
VELOCITY_MODE = 1
POSITION_MODE = 3
EXTENDED_POSITION_MODE = 4
"""Multi-turn position control, -256 to 256 revolutions."""
CURRENT_BASED_POSITION_MODE = 5
"""Multi-turn position control with the current limited to Goal Current(102)."""
PWM_MODE = 16
OPERATING_MODES = (CURRENT_MODE, VELOCITY_MODE, POSITION_MODE, EXTENDED_POSITION_MODE,
                   CURRENT_BASED_POSITION_MODE, PWM_MODE)

BAUD_RATES = {0: 9600, 1: 57600, 2: 115200, 3: 1_000_000, 4: 2_000_000, 5: 3_000_000,
              6: 4_000_000, 7: 4_500_000}
"""Baud Rate(8) value -> bits per second."""
RETURN_DELAY_UNIT_S = 2e-6

# Units
CURRENT_UNIT_MA = 2.69
CURRENT_LIMIT_MAX = 1193
PROFILE_VELOCITY_UNIT_RPM = 0.229
PROFILE_ACCELERATION_UNIT_RPM2 = 214.577
PROFILE_MAX = 32767
TEMPERATURE_MAX_C = 100
"""Top of Temperature Limit's range: a Present Temperature above it is no reading."""

# Hardware Error Status(70) bits (e-Manual, Shutdown(63)); any of them clears Torque Enable
INPUT_VOLTAGE_ERROR = 0x01
OVERHEATING_ERROR = 0x04
MOTOR_ENCODER_ERROR = 0x08
ELECTRICAL_SHOCK_ERROR = 0x10
OVERLOAD_ERROR = 0x20
HW_ERROR_BITS = (INPUT_VOLTAGE_ERROR | OVERHEATING_ERROR | MOTOR_ENCODER_ERROR
                 | ELECTRICAL_SHOCK_ERROR | OVERLOAD_ERROR)

# Status packet Error field (e-Manual, Protocol 2.0, Status Packet)
ALERT = 0x80
"""Set in every status packet while Hardware Error Status is not 0."""
RESULT_FAIL = 0x01
INSTRUCTION_ERROR = 0x02
CRC_ERROR = 0x03
DATA_RANGE_ERROR = 0x04
DATA_LENGTH_ERROR = 0x05
DATA_LIMIT_ERROR = 0x06
ACCESS_ERROR = 0x07

REGISTERS = tuple(v for v in dict(globals()).values() if isinstance(v, Register))
"""Every register above, in address order."""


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
    """Indirect Address n, n = 1..56."""
    first, k = (INDIRECT_ADDRESS_1, n - 1) if n <= INDIRECT_COUNT else (INDIRECT_ADDRESS_29,
                                                                         n - 29)
    data = indirect_data(n).address
    return first._replace(name=f"Indirect Address {n}", address=first.address + 2 * k,
                          initial=data)


def indirect_data(n: int) -> Register:
    """Indirect Data n, n = 1..56."""
    first, k = (INDIRECT_DATA_1, n - 1) if n <= INDIRECT_COUNT else (INDIRECT_DATA_29, n - 29)
    return first._replace(name=f"Indirect Data {n}", address=first.address + k)
