"""The runner: one experiment's trials handed out over Zenoh, its results kept in
`<out>/results.jsonl` (docs/experiments.md)."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from collections import Counter, deque
from dataclasses import replace
from pathlib import Path

import zenoh

from sim.experiments.protocol import Protocol
from sim.experiments.protocol import load as load_protocol
from tendril import bus, keys
from tendril.files import write_atomic
from tendril.messages import BadPayload, TrialResult, as_dict, decode, encode

RESULTS = "results.jsonl"
"""One JSON line a trial, the trial's spec and its result, written as it comes."""
PROTOCOL = "protocol.toml"
RECORDED = "recorded.json"
"""When the run first recorded its protocol (its predictions with it), before any result:
written once, kept when the run is resumed or extended."""
LEASE_S = 1800.0
"""A trial out this long with one worker is handed to another as well."""
ATTEMPTS = 3
"""Failures of one trial before it is kept as failed."""
LINGER_S = 5.0
"""How long, once every trial is done, the runner goes on answering `done` while workers
are still live."""


def extends(protocol: Protocol, before: Protocol) -> bool:
    """Whether `protocol` is `before`, or it with more trials: the trials of `before` are
    then the first of `protocol`'s, with the same numbers (trial by trial)."""
    same = replace(protocol, path=before.path, trials=before.trials) == before
    return same and protocol.trials >= before.trials


def load_results(out: Path) -> dict[int, dict]:
    """The rows of `<out>/results.jsonl` by trial index (none when there is no file)."""
    path = out / RESULTS
    if not path.exists():
        return {}
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return {row["index"]: row for row in rows}


Shard = tuple[int, int]
"""(I, N): the trials whose index is I modulo N."""


def parse_shard(text: str) -> Shard:
    """`I/N` -> (I, N); ValueError saying what is wrong."""
    index, sep, count = text.partition("/")
    if not (sep and index.isdigit() and count.isdigit() and 0 <= int(index) < int(count)):
        raise ValueError(f"--shard {text}: expected I/N with 0 <= I < N, e.g. 0/4")
    return int(index), int(count)


class Runner:
    """A Zenoh router that answers `experiment/next` with the next trial not yet done and
    not out with a worker, and keeps each `experiment/result` in RESULTS.

    A trial goes back to the queue when its worker's liveliness token goes away (the
    worker, or its machine, died) or when it has been out LEASE_S; a failed trial is tried
    again, up to ATTEMPTS times. A result for a trial already done is left out (a slow
    worker's, after a retry): trials are lockstep episodes of fixed seeds, so whichever
    worker ran one, its result is the same. Started again on the same `out`, it runs only
    the trials not yet done, also of the same protocol with more trials (`extends`). With a
    shard (`--shard I/N`) it runs only the trials whose index is I modulo N: N runners,
    each with its own router and folder (a cluster scheduler's job array, say), run a
    protocol between them with no central service, and `report` merges their folders."""

    def __init__(self, protocol: Protocol, out: Path, listen: str, shard: Shard = (0, 1)
                 ) -> None:
        self.protocol, self.out, self.endpoint = protocol, out, listen
        self.specs = protocol.trial_specs()
        self.shard = shard
        out.mkdir(parents=True, exist_ok=True)
        saved = out / PROTOCOL
        if saved.exists() and not extends(protocol, load_protocol(saved)):
            raise SystemExit(f"{out} holds the results of another protocol ({saved}): pick "
                             "another --out, or run that protocol (or it with more trials)")
        saved.write_text(protocol.path.read_text())
        recorded = out / RECORDED
        if not recorded.exists():
            write_atomic(recorded, json.dumps({"recorded_at": time.time(),
                                               "protocol": protocol.path.read_text()}) + "\n")
        self.rows = load_results(out)
        self.pending = deque(s.index for s in self.specs if s.index not in self.rows
                             and s.index % shard[1] == shard[0])
        self.leases: dict[int, tuple[str, float]] = {}
        self.failures: Counter[int] = Counter()
        self.live_workers: set[str] = set()
        self.changed = threading.Condition()
        self.router = bus.open_router(listen)
        prefix = keys.prefix(protocol.name)
        self.queryable = self.router.declare_queryable(keys.EXPERIMENT_NEXT.on(protocol.name),
                                                       self._next)
        self.subscriber = self.router.declare_subscriber(
            keys.EXPERIMENT_RESULT.on(protocol.name),
            zenoh.handlers.Callback(self._result, indirect=False))
        self.workers = self.router.liveliness().declare_subscriber(
            f"{prefix}/{keys.EXPERIMENT_WORKERS}/*",
            zenoh.handlers.Callback(self._worker, indirect=False))

    def _next(self, query: zenoh.Query) -> None:
        worker = query.parameters.get("worker") or "?"
        with self.changed:
            if self.pending:
                index = self.pending.popleft()
                self.leases[index] = (worker, time.monotonic())
                query.reply(keys.EXPERIMENT_NEXT.on(self.protocol.name),
                            encode(self.specs[index]))
            else:
                query.reply_err("wait" if self.leases else "done")

    def _result(self, sample: zenoh.Sample) -> None:
        try:
            result = decode(TrialResult, sample.payload.to_bytes())
        except BadPayload as e:
            print(f"runner: a result that does not decode, left out: {e}", file=sys.stderr)
            return
        with self.changed:
            index = result.index
            if not 0 <= index < len(self.specs) or index in self.rows:
                return
            self.leases.pop(index, None)
            if result.failure:
                self.failures[index] += 1
                print(f"runner: trial {index} failed on {result.worker} (attempt "
                      f"{self.failures[index]} of {ATTEMPTS}): {result.failure}", flush=True)
                if self.failures[index] < ATTEMPTS:
                    self.pending.appendleft(index)
                    return
            row = {**as_dict(self.specs[index]), **as_dict(result), "received_at": time.time()}
            row.pop("t"), row.pop("tick")
            self.rows[index] = row
            spec = self.specs[index]
            print(f"runner: trial {index} ({spec.scenario} #{spec.placement} {spec.strategy}, "
                  f"seed {spec.seed}): best {_mm(result.best_distance_mm)}, final "
                  f"{_mm(result.final_distance_mm)}{'' if result.reached else ', not reached'}"
                  f"{', FAILED: ' + result.failure if result.failure else ''}", flush=True)
            with (self.out / RESULTS).open("a") as f:
                f.write(json.dumps(row) + "\n")
            self.changed.notify_all()

    def _worker(self, sample: zenoh.Sample) -> None:
        worker = str(sample.key_expr).rsplit("/", 1)[1]
        with self.changed:
            if sample.kind == zenoh.SampleKind.PUT:
                self.live_workers.add(worker)
                return
            self.live_workers.discard(worker)
            for index in [i for i, (w, _) in self.leases.items() if w == worker]:
                del self.leases[index]
                self.pending.appendleft(index)
                print(f"runner: worker {worker} went away with trial {index}: back in the "
                      "queue", flush=True)

    def _expire_leases(self) -> None:
        now = time.monotonic()
        for index, (worker, since) in list(self.leases.items()):
            if now - since > LEASE_S:
                del self.leases[index]
                self.pending.append(index)
                print(f"runner: trial {index} out with {worker} for {LEASE_S:.0f} s: handed "
                      "out again", flush=True)

    def run(self, local_workers: int) -> list[dict]:
        """Every trial's row of the shard, in trial order, once all are done;
        `local_workers` workers on this machine (others may join from elsewhere)."""
        total = len(self.pending) + len(self.rows)
        already = len(self.rows)
        index, count = self.shard
        which = f" (shard {index}/{count} of {len(self.specs)})" if count > 1 else ""
        print(f"runner: experiment {self.protocol.name}, {total} trials{which} ({already} "
              f"done before), router on {self.endpoint}; more workers: python -m "
              f"sim.experiments worker --connect {self.endpoint} --experiment "
              f"{self.protocol.name}", flush=True)
        logs = self.out / "workers"
        logs.mkdir(exist_ok=True)
        workers = [subprocess.Popen(
            [sys.executable, "-m", "sim.experiments", "worker", "--connect", self.endpoint,
             "--experiment", self.protocol.name, "--out", str(self.out / "trials")],
            stdout=(logs / f"{n}.log").open("w"), stderr=subprocess.STDOUT)
            for n in range(local_workers)]
        started, shown = time.monotonic(), already
        try:
            with self.changed:
                while len(self.rows) < total:
                    self.changed.wait(1.0)
                    self._expire_leases()
                    done = len(self.rows)
                    if done > shown:
                        shown = done
                        elapsed = time.monotonic() - started
                        left = elapsed / (done - already) * (total - done)
                        print(f"runner: {done}/{total} trials ({elapsed:.0f} s, about "
                              f"{left:.0f} s left)", flush=True)
        finally:
            lingering = time.monotonic() + LINGER_S
            while self.live_workers and time.monotonic() < lingering:
                time.sleep(0.1)  # they ask, and hear `done`
            for w in workers:
                try:
                    w.wait(30)
                except subprocess.TimeoutExpired:
                    w.kill()
            self.router.close()
        return [self.rows[s.index] for s in self.specs if s.index in self.rows]


def _mm(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f} mm"
