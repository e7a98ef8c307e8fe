"""The agents of other processes that a launcher's episode may wait for (docs/protocol.md,
Lockstep, 4 and 8): what each said of itself once live (its info: pid, host, command), so
that a stall names a member lost without a word, where it ran and how to start it again;
and, with the launcher's `--drop-lost`, the lockstep let go of it.
"""

from __future__ import annotations

import re
import threading
from collections.abc import Collection, Iterable

import zenoh

from tendril import keys
from tendril.messages import AgentInfo, JoinAsk
from tendril.process import info_in
from tendril.wire import ask_join

ASK_S = 2.0
"""How long an info's or a drop's answers are waited for."""
SAY_EVERY_S = 10.0
"""While tick 0 waits for agents of `--wait-for`, the launcher says so this often."""


class Awaited:
    """The agents of `--wait-for` that tick 0 waits for: the line to say while some are not
    live (after SAY_EVERY_S, then every SAY_EVERY_S), and whether the wait has outlasted
    `stall_s` (the launcher's --stall, as for a lockstep that stops ticking)."""

    def __init__(self, names: Collection[str], stall_s: float) -> None:
        self.names, self.stall_s = set(names), stall_s
        self.since: float | None = None
        self.said_at = 0.0

    def missing(self, live: Collection[str]) -> list[str]:
        return sorted(self.names - set(live))

    def line(self, live: Collection[str], now: float) -> str | None:
        if not (missing := self.missing(live)):
            return None
        if self.since is None:
            self.since = self.said_at = now
        if now - self.said_at < SAY_EVERY_S:
            return None
        self.said_at = now
        return (f"tendril: tick 0 waits for {', '.join(missing)} (--wait-for), not live "
                f"after {now - self.since:.0f} s; live: {', '.join(sorted(live)) or 'none'}")

    def outlasted(self, now: float) -> bool:
        return self.since is not None and now - self.since > self.stall_s


class Remotes:
    """The other launchers' and machines' agents seen live on the arm."""

    def __init__(self, session: zenoh.Session, arm: str, own: Collection[str]) -> None:
        self.session = session
        self.arm = arm
        self.own = own
        self.infos: dict[str, AgentInfo] = {}
        self._lock = threading.Lock()

    def live(self, name: str) -> None:
        """Agent `name` is live: ask it who it is, unless it is the launcher's own."""
        if name in self.own:
            return

        def keep(reply: zenoh.Reply) -> None:
            if (info := info_in(reply)) is not None:  # the key asked names `name`
                with self._lock:
                    self.infos[name] = info

        self.session.get(keys.agent_info(name).on(self.arm),
                         zenoh.handlers.Callback(keep, indirect=False), timeout=ASK_S)

    def lost(self, live: Collection[str], waiting: Iterable[str]) -> list[str]:
        """The remote agents seen live, gone now, that a stage's waiting line names."""
        said = " ".join(waiting)
        with self._lock:
            return sorted(n for n in self.infos
                          if n not in live and re.search(rf"\b{re.escape(n)}\b", said))

    def how_to_resume(self, name: str) -> str:
        info = self.infos[name]
        command = info.command + ("" if "--resume" in info.command.split() else " --resume")
        return (f"{name} (pid {info.pid} on host {info.host}) is gone without a word: start it "
                f"again there with `{command}`, or give --drop-lost to go on without it")

    def drop(self, name: str) -> list[str]:
        """Every stage asked to let go of `name` (its join taken back); those that did."""
        answers, _ = ask_join(self.session, self.arm, JoinAsk(agent=name, from_tick=-1, keys=()),
                              ASK_S)
        with self._lock:
            self.infos.pop(name, None)
        return sorted(n for n, answer in answers.items() if answer.taken)
