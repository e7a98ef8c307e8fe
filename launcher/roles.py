"""What sets an agent apart at launch, as data: the flags only it is given, and its place
in the start and the stop (docs/protocol.md, Launch). An agent not named here is started
with the others and takes the common flags only."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from sim.i2c_link import SOCKET_ENV
from sim.twin import SOCKET


def no_flags(_: argparse.Namespace) -> list[str]:
    return []


@dataclass(frozen=True)
class Role:
    """One agent's start-up, as data."""

    flags: Callable[[argparse.Namespace], list[str]] = no_flags
    """The launcher's flags passed on to this agent only."""
    emulated: Callable[[Path], tuple[list[str], dict[str, str]]] | None = None
    """--emulate: its flags and environment, given the episode's folder."""
    first: bool = False
    """Started before every other and awaited live (the digital twin, whose devices the
    drivers open), stopped after every other (their way out, torque off, still finds its
    devices); composed with none."""
    starts_episode: bool = False
    """Its first reading (the proximity driver) or tick (the simulator, in lockstep) starts
    the exploration: started once every other agent is live, which would miss it else. A
    launcher that runs it runs episodes one after another (--episodes)."""
    clock: bool = False
    """The lockstep's clock, the simulator: it starts the episode in lockstep only, and a
    lockstep that stops ticking is a stall."""
    calibrated: bool = False
    """--emulate: the emulated servos are calibrated (`--calibrate`) before it starts."""
    view: bool = False
    """A view of the network: `--compose all` leaves it out."""
    secure: bool = True
    """Whether secure mode runs it: False for an agent of no identity of its access
    control (docs/security.md)."""


def rerun_flags(args: argparse.Namespace) -> list[str]:
    return [*(["--rerun", args.rerun] if args.rerun else []),
            *(["--rerun-url", args.rerun_url] if args.rerun_url else []),
            *(["--web-port", str(args.rerun_web_port)] if args.rerun_web_port else [])]


def foxglove_flags(args: argparse.Namespace) -> list[str]:
    return ["--port", str(args.foxglove_port)] if args.foxglove_port else []


def emulated_sensors(run_dir: Path) -> tuple[list[str], dict[str, str]]:
    """The proximity driver's I2C bus, the twin's socket (sim/i2c_link.py)."""
    return ["--bus-factory", "sim.i2c_link:connect"], {SOCKET_ENV: str(run_dir / SOCKET)}


ROLES = {
    "sim": Role(starts_episode=True, clock=True),
    "twin": Role(first=True),
    "dynamixel": Role(calibrated=True),
    "proximity": Role(starts_episode=True, emulated=emulated_sensors),
    "rerun_bridge": Role(flags=rerun_flags, view=True),
    "foxglove_bridge": Role(flags=foxglove_flags, view=True, secure=False),
}
COMMON = Role()


def role(name: str) -> Role:
    return ROLES.get(name, COMMON)
