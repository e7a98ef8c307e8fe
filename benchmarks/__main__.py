"""Every speed and memory figure of tendril, each beside its baseline in the same run
(docs/benchmarks.md says what each row measures, and holds the latest table).

A report, not a test: it exits 0 whatever the figures."""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np

from benchmarks import defence, flood, lockstep, network, traffic
from benchmarks.bench_experiments import protocol, trials_per_minute
from benchmarks.delay_proxy import DelayProxy, parse_endpoint
from tendril import bus, config, kinematics
from tendril.messages import MOTORS, MotorState, as_dict, decode, encode

RSS_TARGET_MB = 80.0


@dataclass(frozen=True)
class Row:
    """One figure of the table, beside its baseline of the same run, with its target and by
    how much it is missed. Absolute figures move with the machine's load, which the table's
    head reports (`machine`); the ratios, measured side by side, hold."""

    figure: str
    value: float
    unit: str
    baseline: str = ""
    ratio: float | None = None
    target: str = ""
    gap: str = ""


def at_most(value: float, limit: float, unit: str) -> str:
    return "met" if value <= limit else f"missed by {value - limit:.3g} {unit} " \
        f"(x{value / limit:.2f})"


def at_least(value: float, limit: float, unit: str) -> str:
    return "met" if value >= limit else f"missed by {limit - value:.3g} {unit} " \
        f"(x{value / limit:.2f})"


def hops(endpoint: str, count: int, say: Callable[[str], None]) -> list[Row]:
    """The hop and chain rows."""
    rows = []
    say(f"hop: one relay, {count} round trips each, Agent and raw alternately")
    with network.chains(endpoint, 1) as (agent, raw):
        a, r = network.side_by_side(agent, raw, count)
    ratio = a.p50_us / r.p50_us
    rows += [Row("hop round trip p50 (Agent relay)", a.p50_us, "us",
                 f"raw zenoh-python {r.p50_us:.0f} us", ratio, "<= 1.2x raw",
                 "met" if ratio <= 1.2 else f"missed by x{ratio / 1.2:.2f}"),
             Row("hop round trip p99 (Agent relay)", a.p99_us, "us",
                 f"raw zenoh-python {r.p99_us:.0f} us", a.p99_us / r.p99_us)]
    say(f"chain: four relays, {count} round trips each")
    with network.chains(endpoint, 4) as (agent, raw):
        a, r = network.side_by_side(agent, raw, count)
    rows += [Row("realtime chain, 4 Agent relays and back, p50", a.p50_us / 1000, "ms",
                 f"raw chain {r.p50_us / 1000:.2f} ms", a.p50_us / r.p50_us, "<= 1 ms",
                 at_most(a.p50_us / 1000, 1.0, "ms")),
             Row("realtime chain, 4 Agent relays and back, p99", a.p99_us / 1000, "ms",
                 f"raw chain {r.p99_us / 1000:.2f} ms", a.p99_us / r.p99_us, "<= 3 ms",
                 at_most(a.p99_us / 1000, 3.0, "ms"))]
    return rows


def episodes(endpoint: str, runs: int, say: Callable[[str], None]) -> list[Row]:
    """The lockstep rows: each configuration `runs` times, in turn with the raw replay of
    the default's traffic, medians."""
    configs = {
        "separate, with bridge (default)": ((), 0),
        "separate, without bridge": (("--without", "rerun_bridge"), 0),
        "composed, with bridge": (("--compose", "all"), 0),
        "composed, without bridge": (("--compose", "all", "--without", "rerun_bridge"), 0),
        "separate, with bridge, +1 user agent": ((), 1),
        "separate, with bridge, +4 user agents": ((), 4),
        "separate, with bridge, +8 user agents": ((), 8),
    }
    say("recording the default episode's traffic for its raw replay")
    recorded = traffic.record(endpoint, *lockstep.SHORT)
    seen: dict[str, list[lockstep.Episode]] = {name: [] for name in configs}
    raw: list[float] = []
    for run in range(runs):
        say(f"raw replay {run + 1}/{runs}: {recorded.per_tick():.1f} messages a tick")
        raw.append(traffic.replay(endpoint, recorded))
        for name, (flags, extra) in configs.items():
            say(f"lockstep episode {run + 1}/{runs}: {name}")
            seen[name].append(lockstep.episode(endpoint, *flags, extra_agents=extra))
    rate = {name: statistics.median(e.ticks_per_s for e in got) for name, got in seen.items()}
    ring_per_s = statistics.median(raw)
    composed = rate["composed, with bridge"]
    rows = [Row("raw zenoh-python replay of the default's processes and messages a tick",
                ring_per_s, "ticks/s", f"{recorded.per_tick():.1f} messages a tick")]
    for name, per_s in rate.items():
        if name.startswith("separate"):
            rows.append(Row(f"lockstep ticks/s, {name}", per_s, "ticks/s",
                            f"raw replay {ring_per_s:.0f}/s; composed {composed:.0f}/s",
                            per_s / ring_per_s, ">= 800 and >= 0.9 x raw",
                            _lockstep_gap(per_s, ring_per_s)))
        else:
            rows.append(Row(f"lockstep ticks/s, {name}", per_s, "ticks/s",
                            f"raw replay {ring_per_s:.0f}/s", per_s / ring_per_s, ">= 1500",
                            at_least(per_s, 1500.0, "ticks/s")))
    for name, flags in (("separate, with bridge (default)", ()),
                        ("composed, with bridge", ("--compose", "all"))):
        say(f"tick 0: launch.py --sim {' '.join(flags)}, its own router, 3 times")
        tick0 = statistics.median(lockstep.tick0_s(*flags) for _ in range(3))
        rows.append(Row(f"launch.py --sim to tick 0, {name}", tick0, "s", target="<= 1 s",
                        gap=at_most(tick0, 1.0, "s")))
    peak: dict[str, float] = {}
    for got in (seen["separate, with bridge (default)"], seen["composed, with bridge"]):
        for e in got:
            for agent, mb in e.rss_mb.items():
                peak[agent] = max(peak.get(agent, 0.0), mb)
    separate_total = max(sum(e.rss_mb.values()) for e in seen["separate, with bridge (default)"])
    composed_total = max(sum(e.rss_mb.values()) for e in seen["composed, with bridge"])
    for agent, mb in sorted(peak.items()):
        rows.append(Row(f"RSS {agent}", mb, "MB", target=f"<= {RSS_TARGET_MB:g} MB",
                        gap=at_most(mb, RSS_TARGET_MB, "MB")))
    rows.append(Row("RSS total, separate (every process, the launcher too)", separate_total,
                    "MB", f"composed {composed_total:.0f} MB", separate_total / composed_total))
    cpu = {name: statistics.median(sum(e.cpu_s.values()) / e.ticks for e in seen[name])
           for name in ("separate, with bridge (default)", "composed, with bridge")}
    rows.append(Row("CPU per tick, separate (every process, from tick 0)",
                    cpu["separate, with bridge (default)"] * 1000, "ms",
                    f"composed {cpu['composed, with bridge'] * 1000:.2f} ms",
                    cpu["separate, with bridge (default)"] / cpu["composed, with bridge"]))
    return rows


def _lockstep_gap(per_s: float, ring_per_s: float) -> str:
    gaps = [g for g in (at_least(per_s, 800.0, "ticks/s"),
                        at_least(per_s / ring_per_s, 0.9, "of the raw replay")) if g != "met"]
    return "; ".join(gaps) or "met"


def kinematics_rows(count: int = 2000) -> list[Row]:
    """`kinematics.forward` of `count` pull vectors one by one against one batch."""
    cfg = config.load(None)
    pulls = np.random.default_rng(0).uniform(0.0, cfg.motors.max_pull_mm / 2, (count, 9))
    started = time.perf_counter()
    for pull in pulls:
        kinematics.forward(pull, cfg.robot, cfg.sensors)
    single_us = (time.perf_counter() - started) / count * 1e6
    started = time.perf_counter()
    kinematics.forward(pulls, cfg.robot, cfg.sensors)
    batch_us = (time.perf_counter() - started) / count * 1e6
    return [Row("kinematics.forward, one pull vector", single_us, "us/config",
                f"batch of {count}: {batch_us:.1f} us/config", single_us / batch_us)]


def codec_rows(count: int = 20000) -> list[Row]:
    """The codec (msgspec, checked both ways) against plain msgpack, unchecked, on one
    motor/state."""
    state = MotorState(t=1.0, tick=5, pull_mm=(1.5,) * MOTORS, current_ma=(10.0,) * MOTORS,
                       temperature_c=(30.0,) * MOTORS, hw_error=(0,) * MOTORS, torque_on=True)
    payload = encode(state)
    plain = as_dict(state)

    def per_call_us(fn: Callable[[], object]) -> float:
        started = time.perf_counter()
        for _ in range(count):
            fn()
        return (time.perf_counter() - started) / count * 1e6

    decode_us = per_call_us(lambda: decode(MotorState, payload))
    unpack_us = per_call_us(lambda: msgpack.unpackb(payload))
    encode_us = per_call_us(lambda: encode(state))
    pack_us = per_call_us(lambda: msgpack.packb(plain))
    return [Row("decode a motor/state, checked", decode_us, "us",
                f"msgpack.unpackb, unchecked: {unpack_us:.2f} us", decode_us / unpack_us),
            Row("encode a motor/state, checked", encode_us, "us",
                f"msgpack.packb of its map, unchecked: {pack_us:.2f} us", encode_us / pack_us)]


def suite_row(say: Callable[[str], None]) -> list[Row]:
    workers = os.cpu_count() or 2
    say(f"experiments: 12 default trials (6 rotations, off and proportional), {workers} "
        "workers, then one")
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "bench.toml"
        path.write_text(protocol(6, 6))
        many = trials_per_minute(path, Path(folder) / "many", workers, 6)
        one = trials_per_minute(path, Path(folder) / "one", 1, 6)
    return [Row(f"experiments, default trials per minute ({workers} workers)", many,
                "trials/min", f"one worker {one:.1f}/min", many / one, ">= 30",
                at_least(many, 30.0, "trials/min"))]


def defence_rows(endpoint: str, say: Callable[[str], None]) -> list[Row]:
    limit = 1.0 - defence.RATE_TOLERANCE
    return [Row(f"lockstep ticks/s with the {name} attack on", ratio, "x off",
                f"off, same episode; at most {bound:.3f} at {defence.CONFIDENCE:.0%} "
                f"({phases} phases on)", ratio, f"bound >= {limit:.2f}",
                at_least(bound, limit, "(bound)"))
            for name, ratio, bound, phases in defence.rates(endpoint, say)]


FLOODED_TARGET = 0.6
"""docs/security.md, Denial of service: a flood by one admitted session leaves the arm at
least this share of its rate, the flooder beside it on the machine."""


def flood_rows(say: Callable[[str], None]) -> list[Row]:
    found = flood.rates(say)
    (ratio, bound, phases), (busy, _, _) = found["Flood"], found["Spin"]
    return [Row(f"secure lockstep ticks/s with an admitted identity's flood on "
                f"(security.max_put_hz {config.Security().max_put_hz:g})", ratio, "x off",
                f"its process only busy {busy:.3f}; at most {bound:.3f} at "
                f"{defence.CONFIDENCE:.0%} ({phases} phases on)", ratio / busy,
                f">= {FLOODED_TARGET:g}", at_least(ratio, FLOODED_TARGET, "x off"))]


def machine() -> str:
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    return (f"{platform.node()}: {os.cpu_count()} cores, {platform.python_implementation()} "
            f"{platform.python_version()}, {platform.system()} {platform.release()}; "
            f"load average {load} (1, 5, 15 min)")


def table(rows: list[Row]) -> str:
    lines = ["| figure | value | baseline, same run | ratio | target | gap |",
             "|---|---:|---|---:|---|---|"]
    for r in rows:
        ratio = "" if r.ratio is None else f"{r.ratio:.2f}"
        lines.append(f"| {r.figure} | {r.value:.3g} {r.unit} | {r.baseline} | {ratio} | "
                     f"{r.target} | {r.gap} |")
    return "\n".join(lines)


DELAYS_MS = (0.0, 1.0, 5.0, 20.0)


def remote_rows(endpoint: str, say: Callable[[str], None]) -> list[Row]:
    """The default episode with one user agent behind a link delayed D ms each way
    (benchmarks/delay_proxy.py), which every tick waits for: against the rate the delay
    dictates, one round trip a tick added to the tick of the undelayed link."""
    rates = {}
    for delay_ms in DELAYS_MS:
        say(f"lockstep episode, one remote agent {delay_ms:g} ms away each way")
        proxy = DelayProxy(parse_endpoint(endpoint), delay_ms / 1000.0)
        try:
            rates[delay_ms] = lockstep.episode(endpoint, "--without", "rerun_bridge",
                                               extra_agents=1,
                                               extra_via=proxy.endpoint).ticks_per_s
        finally:
            proxy.close()
    rows = []
    for delay_ms, per_s in rates.items():
        dictated = 1.0 / (1.0 / rates[0.0] + 2 * delay_ms / 1000.0)
        rows.append(Row(f"lockstep ticks/s, a remote agent {delay_ms:g} ms one-way away",
                        per_s, "ticks/s", f"dictated by the delay: {dictated:.0f}/s",
                        per_s / dictated))
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=1,
                   help="lockstep episodes per configuration, medians (default: %(default)s)")
    p.add_argument("--hops", type=int, default=3000,
                   help="round trips per hop and chain figure (default: %(default)s)")
    p.add_argument("--skip-suite", action="store_true", help="leave out the experiments' row")
    p.add_argument("--skip-defence", action="store_true",
                   help="leave out the rates under a stranger's attacks and a flood")
    p.add_argument("--markdown", metavar="FILE", help="also write the table to FILE")
    args = p.parse_args(argv)

    def say(line: str) -> None:
        print(f"benchmarks: {line}", file=sys.stderr, flush=True)

    started = time.monotonic()
    before = machine()
    endpoint = bus.free_endpoint()
    router = bus.open_router(endpoint)
    try:
        rows = hops(endpoint, args.hops, say)
        rows += episodes(endpoint, args.runs, say)
        rows += remote_rows(endpoint, say)
        if not args.skip_defence:
            rows += defence_rows(endpoint, say)
    finally:
        router.close()
    if not args.skip_defence:
        rows += flood_rows(say)
    rows += codec_rows() + kinematics_rows()
    if not args.skip_suite:
        rows += suite_row(say)
    after = machine()
    text = (f"Machine before: {before}\n\nMachine after: {after}\n\n"
            f"Took {time.monotonic() - started:.0f} s.\n\n{table(rows)}\n")
    print(text)
    if args.markdown:
        Path(args.markdown).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
