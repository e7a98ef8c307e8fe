"""Benchmark of the servo bus: bytes and time of one driver cycle, per baud rate, for nine
emulated XM430s (docs/hardware.md holds the figures).

A report, not a test: it always exits 0 (other load on the machine shows in the figures)."""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import numpy as np

from drivers import xm430
from drivers.servo_chain import CommError, ServoChain
from sim.dynamixel_emulator import FAST_SYNC_READ, SYNC_READ, SYNC_WRITE, DynamixelBus, Servo
from tendril.config import Motors

IDS = tuple(range(1, 10))
BAUD_RATES = (57600, 115200, 1_000_000, 2_000_000, 4_000_000)
MINIMUM_BYTES = 207
"""SYNC WRITE of nine 4-byte goals (59) + FAST SYNC READ of nine 9-byte blocks (23 + 125)."""
PERIOD_S = 0.05
"""A cycle must fit in 1 / motors.state_rate_hz."""


def measure(baudrate: int, firmware: int, cycles: int, return_delay_us: float
            ) -> tuple[float, float, float, float, int]:
    """(bytes, wire ms, measured ms, the driver's CPU ms) per cycle of its exchanges (the
    CPU of the thread that runs them: the emulated servos run on one of their own), and
    the cycles lost (a status that did not come in time, as on a loaded machine: counted,
    as the driver counts them, and the cycle run again, as the driver's next cycle would).

    The servos are emulated (sim/dynamixel_emulator.py), timed on the wire: 10 bits a byte,
    Return Delay Time before each status. The driver's own exchanges (drivers/servo_chain.py,
    the real Dynamixel SDK) run back to back: one SYNC WRITE of the goals and one read of
    the state blocks, FAST SYNC READ (firmware v45 and later) or SYNC READ (older). The
    measured time goes through the SDK on a pseudo-terminal, with no USB latency timer: add
    up to 16 ms per status read on a U2D2 whose latency timer is not set to 1 ms."""
    servos = [Servo(i, position_ticks=1000 * i, baudrate=baudrate, firmware=firmware)
              for i in IDS]
    for servo in servos:
        servo.poke(xm430.RETURN_DELAY_TIME, round(return_delay_us / 2))
    with DynamixelBus(servos) as bus, tempfile.TemporaryDirectory() as folder:
        chain = ServoChain(Motors(port=bus.port, baudrate=baudrate, ids=IDS,
                                  calibration_file=f"{folder}/servos.toml"))
        chain.open()
        chain.check_models()
        for dxl_id in IDS:
            chain.configure(dxl_id)
        read = FAST_SYNC_READ if chain.fast else SYNC_READ
        goal = np.array([1000 * i for i in IDS])
        times, cpu, lost = [], [], 0
        with bus.lock:
            before = (bus.wire_bytes.copy(), bus.wire_s.copy(), bus.packets.copy())
        while len(times) < cycles:
            start, start_cpu = time.perf_counter(), time.thread_time()
            try:
                chain.write_goal(goal)
                chain.read()
            except CommError:
                lost += 1
                continue
            times.append(time.perf_counter() - start)
            cpu.append(time.thread_time() - start_cpu)
        with bus.lock:
            after = (bus.wire_bytes, bus.wire_s, bus.packets)
        chain.close()
    count = after[2][read] - before[2][read]  # the lost cycles' bytes too
    per_cycle = [sum(a[k] - b[k] for k in (SYNC_WRITE, read)) / count
                 for a, b in zip(after[:2], before[:2], strict=True)]
    return (per_cycle[0], per_cycle[1] * 1e3, statistics.median(times) * 1e3,
            statistics.median(cpu) * 1e3, lost)


def main() -> None:
    p = argparse.ArgumentParser(prog="python -m benchmarks.bench_servo_bus",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--cycles", type=int, default=40, help="cycles per figure (default: 40)")
    p.add_argument("--return-delay-us", type=float, default=500.0,
                   help="Return Delay Time of every servo (default: the factory 500 us)")
    args = p.parse_args()
    print(f"nine servos, Return Delay Time {args.return_delay_us:g} us; the cycle period is "
          f"{PERIOD_S * 1e3:g} ms; the Protocol 2.0 minimum is {MINIMUM_BYTES} bytes a cycle")
    print(f"{'baud':>9}  {'read':<14} {'bytes':>5} {'x min':>6} {'wire ms':>8} "
          f"{'measured ms':>12} {'of period':>9} {'CPU ms':>7} {'lost':>5}")
    for baudrate in BAUD_RATES:
        for firmware, kind in ((46, "FAST SYNC READ"), (44, "SYNC READ")):
            bytes_, wire_ms, measured_ms, cpu_ms, lost = measure(
                baudrate, firmware, args.cycles, args.return_delay_us)
            print(f"{baudrate:>9}  {kind:<14} {bytes_:>5.0f} {bytes_ / MINIMUM_BYTES:>6.2f} "
                  f"{wire_ms:>8.1f} {measured_ms:>12.1f} {measured_ms / (PERIOD_S * 1e3):>8.0%} "
                  f"{cpu_ms:>7.2f} {lost:>5}")


if __name__ == "__main__":
    main()
