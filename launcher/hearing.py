"""What the launcher hears on the arm's network: who is live, and of the episode under way
its newest tick, its results, its estops, what its stages wait for, and where a replay
left the recording."""

from __future__ import annotations

import contextlib
import re
import time
from collections.abc import Callable

import zenoh

from sim.recorded_world import DIVERGED
from tendril import keys
from tendril.messages import Clock, EpisodeResult, Estop, Log, decode
from tendril.remotes import Remotes

DIVERGED_AT = re.compile(rf"{DIVERGED} at tick (\d+):")
"""The simulator's warning that a replay's goals left the recording's, and where."""


class Hearing:
    """The launcher's subscriptions, and what came on them; the callbacks run on Zenoh's
    threads and only keep what they heard."""

    def __init__(self, session: zenoh.Session, arm: str, remotes: Remotes,
                 say: Callable[[str], None], lockstep_window: int) -> None:
        self.remotes = remotes
        self.say = say
        self.live: set[str] = set()
        self.live_changes = 0
        self.new_episode(lockstep_window)
        prefix = keys.prefix(arm)
        self.watchers = [
            session.liveliness().declare_subscriber(f"{prefix}/{keys.AGENTS_ANY}",
                                                    self._on_liveliness, history=True),
            session.declare_subscriber(keys.EPISODE_RESULT.on(arm), self._on_result),
            session.declare_subscriber(keys.ESTOP.on(arm), self._on_estop),
            session.declare_subscriber(keys.CLOCK.on(arm), self._on_clock),
            session.declare_subscriber(keys.LOG_ANY.on(arm), self._on_log),
        ]

    def new_episode(self, lockstep_window: int) -> None:
        """Forget the episode before's; a tick more than `lockstep_window` beyond the newest
        is a stranger's (docs/protocol.md, Lockstep, 9), not the simulator's."""
        self.window = lockstep_window
        self.results: list[EpisodeResult] = []
        self.clock = (-1, time.monotonic())
        """The newest lockstep tick, and when it came."""
        self.diverged_at: int | None = None
        """--replay: the first tick whose goal was not the recording's, as the simulator
        said."""
        self.waiting: dict[str, str] = {}
        """Per agent, its newest warning that a tick waits for something."""
        self.estops: list[dict[str, object]] = []
        """The estops engaged during the episode: reason, and the newest tick then."""

    def close(self) -> None:
        for w in self.watchers:
            w.undeclare()

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        name = keys.agent_in(str(sample.key_expr))
        self.live_changes += 1
        if sample.kind == zenoh.SampleKind.PUT:
            self.live.add(name)
            self.remotes.live(name)
        else:
            self.live.discard(name)

    def _on_clock(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(ValueError):
            tick = decode(Clock, sample.payload.to_bytes()).tick
            if self.clock[0] < tick <= max(self.clock[0], 0) + self.window:
                self.clock = (tick, time.monotonic())

    def _on_log(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(ValueError):
            log = decode(Log, sample.payload.to_bytes())
            if log.level == "WARNING" and ": waiting " in log.msg:
                self.waiting[str(sample.key_expr).rsplit("/", 1)[-1]] = log.msg
            elif log.level == "WARNING" and (diverged := DIVERGED_AT.match(log.msg)):
                self.diverged_at = int(diverged[1])

    def _on_result(self, sample: zenoh.Sample) -> None:
        try:
            self.results.append(decode(EpisodeResult, sample.payload.to_bytes()))
        except ValueError as e:
            self.say(f"tendril: ignored a malformed episode/result: {e}")

    def _on_estop(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(ValueError):
            estop = decode(Estop, sample.payload.to_bytes())
            if not estop.clear:
                self.estops.append({"reason": estop.reason, "tick": self.clock[0]})
