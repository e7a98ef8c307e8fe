"""The bench's check-up: on which port, at which baud rate, with which ids and firmware the
servos answer, and whether the sensors answer where the config says; what to change
(docs/hardware.md). Exit 0 when the drivers will find what the config says, 1 with what to
fix, 2 for a config it cannot read."""

from __future__ import annotations

import argparse
import dataclasses
import glob
import shlex
import sys
from collections.abc import Callable

from drivers import xm430
from drivers.proximity import (
    ProximityError,
    answers,
    load_factory,
    missing_sensor,
    open_bus,
    sensor_buses,
    where,
)
from drivers.servo_chain import CHECK_CHAIN, DriverError, ServoChain
from drivers.vl53l0x import DEFAULT_ADDRESS
from tendril import config

FACTORY_BAUD = xm430.BAUD_RATES[1]
SCAN_ORDER = sorted(xm430.BAUD_RATES.values(),
                    key=lambda baud: (baud != FACTORY_BAUD, baud == 9600, baud))
"""The factory rate first, the slowest to scan (a broadcast PING waits for 253 answers'
worth of bytes: 4.5 s at 9600) last."""
PORTS = ("/dev/serial/by-id/*", "/dev/ttyUSB*", "/dev/ttyACM*")
BUS_FACTORY = "smbus2:SMBus"

Found = dict[int, dict[int, tuple[int, int]]]
"""baud -> {id: (model number, firmware version)} of every rate some servo answers at."""


def scan(motors: config.Motors, say: Callable[[str], None]) -> Found:
    """Every servo on motors.port, at each rate of SCAN_ORDER: a broadcast PING (e-Manual,
    Protocol 2.0, Ping) at every rate of Baud Rate(8) finds every servo's id, model number
    and firmware version."""
    found: Found = {}
    for baud in SCAN_ORDER:
        chain = ServoChain(dataclasses.replace(motors, baudrate=baud))
        if chain.port.getCFlagBaud(baud) < 0:
            say(f"{baud:>8} baud: not scanned, the Dynamixel SDK cannot set it")
            continue
        chain.open()
        try:
            servos = chain.scan()
        finally:
            chain.close()
        say(f"{baud:>8} baud: " + (", ".join(
            f"id {i} (model {m}, firmware v{f})" for i, (m, f) in sorted(servos.items()))
            or "none"))
        if servos:
            found[baud] = servos
    return found


def advice(motors: config.Motors, found: Found) -> tuple[list[str], list[str]]:
    """(what to fix, what to know) for the driver to find the servos the config names: to
    fix, servos of motors.ids that answer at no rate (power, cables, ids), or at another
    rate than motors.baudrate, servos that answer but are not in motors.ids (they share the
    bus), a model other than the XM430-W210; to know, firmware older than v45, which has no
    FAST SYNC READ, so the driver falls back to SYNC READ (said, not a fault)."""
    at = {i: baud for baud, servos in found.items() for i in servos}
    what = {i: servo for servos in found.values() for i, servo in servos.items()}
    fix, know = [], []
    if missing := [i for i in motors.ids if i not in at]:
        fix.append(f"servos {missing} of motors.ids answer at no baud rate: {CHECK_CHAIN}")
    elsewhere = {i: baud for i, baud in at.items() if i in motors.ids and baud != motors.baudrate}
    if elsewhere:
        rates = sorted(set(elsewhere.values()))
        fix.append(f"servos {sorted(elsewhere)} answer at {rates} baud, not at motors.baudrate "
                   f"= {motors.baudrate}: set motors.baudrate = {rates[0]} in the config (or "
                   f"--set motors.baudrate={rates[0]}), or their Baud Rate(8) with Dynamixel "
                   f"Wizard")
    if extra := sorted(i for i in at if i not in motors.ids):
        fix.append(f"servos {extra} answer but are not in motors.ids {list(motors.ids)}: add "
                   f"them there, or take them off the bus")
    if wrong := {i: m for i, (m, _) in what.items() if m != xm430.MODEL_XM430_W210}:
        fix.append(f"servos of another model {wrong} (id: model number): the driver drives "
                   f"XM430-W210 ({xm430.MODEL_XM430_W210}) only")
    old = {i: f for i, (_, f) in what.items() if f < xm430.FAST_SYNC_READ_FIRMWARE}
    if old:
        know.append(f"servos {sorted(old)} have firmware {sorted(set(old.values()))}, older "
                    f"than v{xm430.FAST_SYNC_READ_FIRMWARE}: no FAST SYNC READ, so the driver "
                    f"reads with SYNC READ (55 bytes more a cycle); Dynamixel Wizard's firmware "
                    f"update brings it")
    return fix, know


def check_sensors(sensors: config.Sensors, factory: str, readdress: str,
                  say: Callable[[str], None]) -> list[str]:
    """What to fix for the proximity driver to find every sensor where the config says;
    `readdress` is the command that moves a sensor waiting at 0x29. On I2C bus
    sensors.i2c_bus, through the TCA9548A at sensors.mux_address if set (its control
    register read back), each sensor's address is asked for the VL53L0X's model id (UM2039:
    register 0xC0 reads 0xEE). Nothing is written to a sensor: the doctor moves none."""
    try:
        bus = open_bus(load_factory(factory), sensors.i2c_bus)
    except ProximityError as e:
        return [str(e)]
    try:
        buses = sensor_buses(bus, sensors)
        if sensors.mux_address:
            say(f"TCA9548A at 0x{sensors.mux_address:02X} on I2C bus {sensors.i2c_bus}: answers")
        fix = []
        for index, (channel, address) in enumerate(zip(buses, sensors.i2c_addresses,
                                                        strict=True)):
            if answers(channel, address):
                say(f"sensor {index} at {where(index, sensors)}: a VL53L0X answers")
            elif address != DEFAULT_ADDRESS and answers(channel, DEFAULT_ADDRESS):
                fix.append(f"sensor {index} is not at {where(index, sensors)}, and a VL53L0X "
                           f"waits at 0x29 there: `{readdress}` moves it")
            else:
                fix.append(str(missing_sensor(index, sensors)))
        return fix
    except ProximityError as e:
        return [str(e)]
    finally:
        close = getattr(bus, "close", None)
        if close is not None:
            close()


def with_flags(command: str, args: argparse.Namespace) -> str:
    """`command` with this doctor's --config, --set and --bus-factory, to work as printed."""
    return " ".join([config.command_with(command, args.config, args.set),
                     *([f"--bus-factory {shlex.quote(args.bus_factory)}"]
                       if args.bus_factory != BUS_FACTORY else [])])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m drivers.doctor",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--config", metavar="FILE", help="TOML config file (default: paper values)")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                   help="override one config value, as launch.py's --set does")
    p.add_argument("--only", choices=("servos", "sensors"),
                   help="check only the servos or only the sensors (default: both)")
    p.add_argument("--bus-factory", default=BUS_FACTORY, metavar="MODULE:CALLABLE",
                   help="what opens the I2C bus, as drivers.proximity's (default: %(default)s)")
    args = p.parse_args(argv)
    try:
        cfg = config.load_set(args.config, args.set)
    except config.ConfigError as e:
        print(f"doctor: {e}", file=sys.stderr)
        return 2
    fix = [] if args.only == "sensors" else check_servos(cfg.motors)
    if args.only != "servos":
        s = cfg.sensors
        print(f"doctor: sensors on I2C bus {s.i2c_bus} at "
              f"{[f'0x{a:02X}' for a in s.i2c_addresses]}"
              + (f", TCA9548A 0x{s.mux_address:02X} channels {list(s.mux_channels)}"
                 if s.mux_address else ""))
        found = check_sensors(s, args.bus_factory,
                              with_flags("python -m drivers.proximity --readdress", args),
                              lambda line: print(f"doctor: {line}", flush=True))
        fix += found
        for line in found:
            print(f"doctor: fix: {line}")
        if not found:
            print(f"doctor: the proximity driver will find sensors "
                  f"{list(range(len(s.i2c_addresses)))}")
    return 1 if fix else 0


def check_servos(motors: config.Motors) -> list[str]:
    """The servos' check, printed; what to fix. With motors.port missing, the serial ports
    that are there are named."""
    print(f"doctor: servos on {motors.port}, every baud rate (motors.ids {list(motors.ids)}, "
          f"motors.baudrate {motors.baudrate})")
    try:
        found = scan(motors, lambda line: print(f"doctor: {line}", flush=True))
    except DriverError as e:
        there = sorted({port for pattern in PORTS for port in glob.glob(pattern)})
        print(f"doctor: {e}\ndoctor: serial ports here: {', '.join(there) or 'none'}")
        return [str(e)]
    fix, know = advice(motors, found)
    for line in know:
        print(f"doctor: note: {line}")
    for line in fix:
        print(f"doctor: fix: {line}")
    if not fix:
        print(f"doctor: the driver will find servos {list(motors.ids)} on {motors.port} at "
              f"{motors.baudrate} baud")
    return fix

if __name__ == "__main__":
    sys.exit(main())
