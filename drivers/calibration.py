"""The servos' calibration: where each tendon's zero (the taut rest, arm straight) lies, as
`python -m drivers.dynamixel --calibrate` writes it once, with the arm straight and the
tendons taut (paper II: the motors are mounted "such that the tendons are taut"; see
docs/hardware.md, Servos)."""

from __future__ import annotations

import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

from tendril.config import Motors
from tendril.files import write_atomic


class CalibrationError(RuntimeError):
    """No calibration, or one that does not fit the servos; the message says what to do."""


def how(command: str) -> str:
    """What to do about a calibration that is missing or does not fit: `command` is the
    --calibrate command for these servos, as it runs (`drivers.dynamixel`)."""
    return f"straighten the arm, tension the tendons, then run `{command}`"


@dataclass(frozen=True)
class ServoZero:
    """A servo's zero, in two numbers. At power-on an XM430 counts Present Position again
    within one turn (e-Manual, Present Position(132)), so the turn count of a multi-turn
    zero does not survive; where the zero lies within a turn does, and
    `tendril.servo.zero_near` finds the one turn of it that puts the pull where a tendon
    can be. A Homing Offset that no longer matches says the servo was reset to its factory
    settings, replaced or set up by another program: calibrate again."""

    homing_offset: int
    """Homing Offset(20) as calibrated, kept in the servo's EEPROM (Present Position =
    actual position + Homing Offset): it puts the zero at a whole number of turns."""
    zero_ticks: int
    """Present Position of the taut rest at calibration; the zero lies at this position
    modulo one turn ever after."""


def path_of(motors: Motors) -> Path:
    return Path(motors.calibration_file).expanduser()


def load(motors: Motors, command: str) -> dict[int, ServoZero]:
    """The calibration of every servo of `motors.ids`, or a `CalibrationError` saying to
    run `command`."""
    path = path_of(motors)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise CalibrationError(f"the servos are not calibrated (no {path}): "
                               f"{how(command)}") from None
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise CalibrationError(f"cannot read the calibration {path}: {e}; "
                               f"{how(command)}") from None
    servos = data.get("servo", {})
    zeros = {}
    for dxl_id in motors.ids:
        entry = servos.get(str(dxl_id))
        try:
            zeros[dxl_id] = ServoZero(int(entry["homing_offset"]), int(entry["zero_ticks"]))
        except (TypeError, KeyError, ValueError):
            raise CalibrationError(f"{path} has no calibration of servo {dxl_id} (of "
                                   f"motors.ids {list(motors.ids)}): {how(command)}") from None
    return zeros


def save(motors: Motors, zeros: dict[int, ServoZero]) -> Path:
    """Write the calibration file (its folder made if need be), whole or not at all
    (tendril.files.write_atomic: a torn calibration would put a tendon's zero elsewhere);
    its path. DiskError when it cannot be written. The file is TOML,
    `motors.calibration_file`:

        # python -m drivers.dynamixel --calibrate, 2026-12-15 14:00:00, /dev/ttyUSB0
        [servo.1]
        homing_offset = -1808
        zero_ticks = 8192
    """
    path = path_of(motors)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [f"# python -m drivers.dynamixel --calibrate, {time.strftime('%Y-%m-%d %H:%M:%S')}, "
             f"{motors.port}: the taut rest (arm straight) of every tendon"]
    for dxl_id, zero in zeros.items():
        lines += ["", f"[servo.{dxl_id}]", f"homing_offset = {zero.homing_offset}",
                  f"zero_ticks = {zero.zero_ticks}"]
    write_atomic(path, "\n".join(lines) + "\n")
    return path
