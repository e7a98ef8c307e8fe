"""`python -m agents.rerun_bridge`: the Rerun bridge agent (agents/rerun_bridge/__init__.py)."""

from __future__ import annotations

import argparse
import contextlib
import os
import resource
import threading
import time
from pathlib import Path

import msgspec
import zenoh

from agents.rerun_bridge.entities import DEFAULT_URL, DEFAULT_WEB_PORT, OUTPUTS, VIEWERS
from tendril import keys
from tendril.agent import Agent, every
from tendril.cli.agents import list_agents
from tendril.lockstep import parse_source
from tendril.messages import AgentInfo, BadPayload
from tendril.tap import Tap
from tendril.throttle import worth_a_line

ZENOH_RUNTIME = "(rx: (worker_threads: 1))"
"""The bridge's Zenoh runtime (the `ZENOH_RUNTIME` environment variable overrides it)."""
FLUSH_S = 0.5
"""How often the main thread logs what has come: each round costs a `send_columns` per
entity, about 0.3 ms each, whatever the number of rows."""
QUEUE_MAX = 50_000
"""Messages that may wait for the main thread (about 20 s of a lockstep run), by default;
when more come, Zenoh lets the oldest go."""
FLUSH_TIMEOUT_S = 0.5
"""How long the exit waits for Rerun to take what is left."""
EXIT_WAIT_S = 1.0
"""How long the exit may then wait for a viewer (within the launcher's 2 s grace)."""
SETTLE_S = 0.2
"""How long the graph waits after an agent came or went, for the others of a burst."""
INFO_TIMEOUT_S = 1.0
"""How long an agent has to answer its info queryable."""
SENT_REMEMBERED = 8192
"""Lockstep messages remembered to know a copy sent again (docs/protocol.md, Lockstep, 7):
a copy is of a stage's newest tick, sent while the ticks stall, so that a few ticks'
messages (about 30 each) would do; these are a second of a lockstep run."""


def idle_priority() -> None:
    """Run the calling thread, and the threads it starts, on CPU time the control loop
    leaves idle: Linux's SCHED_IDLE (the least weight, never preempting), elsewhere the
    lowest priority. Zenoh's threads too: receiving costs the bridge as much as logging.
    Priority is not isolation: on a small VM the loop still feels the bridge's CPU
    (docs/rerun.md), so the bridge is kept cheap as well."""
    if hasattr(os, "SCHED_IDLE"):
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    else:
        os.nice(19)


def normal_priority() -> None:
    """Every thread of the process back at normal priority (Linux; elsewhere nothing), for
    the exit: Rerun's batcher and file writer, started at idle priority, must write the
    recording's tail within the exit's time even on a busy machine."""
    if not hasattr(os, "SCHED_IDLE"):
        return
    for task in Path("/proc/self/task").iterdir():
        with contextlib.suppress(OSError):  # a thread that ended meanwhile
            os.sched_setscheduler(int(task.name), os.SCHED_OTHER, os.sched_param(0))


class RerunBridge(Agent):
    """Log the arm's whole network to Rerun: 3D arm, time series, agents' graph, logs."""

    recorder = None
    """The Recorder: with `--rerun save` from the first round on, with a viewer before the
    bridge is live; None with `--rerun off`: the bridge is live but logs nothing."""

    def run(self) -> int:
        # before the session opens, whose threads inherit both: one Zenoh receiving thread
        # (two cost the bridge 40% more CPU in handing samples over), at idle priority
        os.environ.setdefault("ZENOH_RUNTIME", ZENOH_RUNTIME)
        idle_priority()
        code = super().run()
        if self.args.rerun in VIEWERS:  # the exit closes the recording (the file gets its
            # footer), unless a viewer that stopped reading holds that up: then, at most this
            watchdog = threading.Timer(EXIT_WAIT_S, os._exit, (code,))
            watchdog.daemon = True
            watchdog.start()
        return code

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--rerun", choices=OUTPUTS, default="save",
                            help="save: only <run dir>/recording.rrd; spawn: also a native "
                            "viewer (the web viewer without a display); serve: also a web "
                            "viewer for a headless machine; connect: also a running viewer; "
                            "off: log nothing (default: %(default)s)")
        parser.add_argument("--rerun-url", default=DEFAULT_URL, metavar="URL",
                            help="connect: the viewer's gRPC URL; spawn, serve: where the "
                            "bridge's gRPC server (and serve's web page) listens, 127.0.0.1 "
                            "this machine only, 0.0.0.0 or this machine's name or address "
                            "other machines too (default: %(default)s)")
        parser.add_argument("--web-port", type=int, default=DEFAULT_WEB_PORT, metavar="PORT",
                            help="serve: the web viewer's HTTP port (default: %(default)s)")
        parser.add_argument("--queue", type=int, default=QUEUE_MAX, metavar="N",
                            help="messages that may wait for the bridge; when more come, the "
                            "oldest are let go and counted as dropped (default: %(default)s)")
        parser.add_argument("--shape-every", type=int, default=10, metavar="N",
                            help="draw the arm's shape (the 3D scene and the tip) every Nth "
                            "tick (default: %(default)s)")

    def setup(self) -> None:
        if not self.logging_on:
            self.log.info("rerun off: logging nothing")
            return
        self.changed = threading.Event()
        """Set when an agent came or went."""
        self.done = threading.Event()
        self.agents: list[AgentInfo] = []
        """The newest answer of the agents' info queryables, written by the querier thread."""
        self.agents_logged = self.agents
        prefix = keys.prefix(self.arm)
        self.queue = max(self.args.queue, 1)
        self.sent: dict[tuple[str, str, int, bytes], None] = {}
        """(key, agent, seq, payload) of the newest lockstep messages, oldest first."""
        self.copies = 0
        self.tap = Tap(self.session, self.arm, self.queue, self.cfg.network.max_payload_bytes)
        self.liveliness = self.session.liveliness().declare_subscriber(
            f"{prefix}/{keys.AGENTS_ANY}", lambda _: self.changed.set(), history=True)
        self.querier = threading.Thread(target=self.query_agents, name="agents", daemon=True)
        self.querier.start()
        if self.args.rerun in VIEWERS:  # whoever watches opens the printed URL once live
            self.open()

    def open(self) -> None:
        """The recording, and the viewer `--rerun` asks for: the Rerun SDK imported now.
        To save only, that is after the bridge is live (what came meanwhile waits in the
        ring), so that its 0.8 s is not before tick 0; a viewer is open before then."""
        from agents.rerun_bridge.recorder import Recorder
        from agents.rerun_bridge.viewer import open_recording

        self.rec = open_recording(self.args, self.arm, self.log)
        self.recorder = Recorder(self.rec, self.cfg, max(self.args.shape_every, 1))

    @property
    def logging_on(self) -> bool:
        """Whether the bridge logs (`--rerun` other than off)."""
        return self.args.rerun != "off"

    def info(self) -> AgentInfo:
        subscribes = ("**", keys.AGENTS_ANY) if self.logging_on else ()
        return msgspec.structs.replace(super().info(), subscribes=subscribes)

    def query_agents(self) -> None:
        """Off the main thread: every live agent's info each time one comes or goes, and
        again while one has not answered yet."""
        while not self.done.is_set():
            if not self.changed.wait(0.2):
                continue
            time.sleep(SETTLE_S)
            self.changed.clear()
            try:
                infos = list_agents(self.session, self.arm, INFO_TIMEOUT_S)
            except Exception:  # the session closes under us on the way out
                return
            self.agents = infos
            if any(i.pid < 0 for i in infos):
                self.changed.set()

    @every(FLUSH_S)
    def drain(self) -> None:
        """Log what has come since the last round, then send it."""
        if not self.logging_on:
            return
        if self.recorder is None:
            self.open()
        for key, sample in self.tap.round(self.drop):
            if not self.sent_again(key, sample.attachment, payload := sample.payload.to_bytes()):
                self.deliver(key, payload)
        if self.agents is not self.agents_logged:
            self.agents_logged = self.agents
            self.recorder.network(self.agents_logged)
        self.recorder.send()

    def sent_again(self, key: str, attachment: zenoh.ZBytes | None, payload: bytes) -> bool:
        """Whether the message is a copy of a lockstep message already logged: same key, same
        source and same payload (its tick included), sent again to heal a loss; it would
        log the same value twice at one tick. Messages of no lockstep source are all logged."""
        if attachment is None or (source := parse_source(attachment.to_bytes())) is None:
            return False
        sent = (key, source.agent, source.seq, payload)  # a copy's source ends in #again
        if sent in self.sent:
            self.copies += 1
            return True
        self.sent[sent] = None
        if len(self.sent) > SENT_REMEMBERED:
            del self.sent[next(iter(self.sent))]
        return False

    def deliver(self, relative_key: str, payload: bytes) -> None:
        try:
            self.recorder.accept(relative_key, payload)
        except BadPayload as e:
            self.drop(relative_key, str(e))
        except Exception:  # one message that cannot be drawn must not stop the others
            self.handler_errors += 1
            if worth_a_line(self.handler_errors, 5, 1000):
                self.log.exception("could not log %s", relative_key)

    def teardown(self) -> None:
        if not self.logging_on:
            return
        self.done.set()
        normal_priority()
        self.drain()
        self.recorder.close()
        try:
            self.rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        except RuntimeError as e:  # the file has it all; a viewer that went away has not
            self.log.warning("the viewer did not take everything within %.1f s: %s",
                             FLUSH_TIMEOUT_S, e)
        if self.args.rerun not in VIEWERS:  # the file sink dropped writes the RRD footer; a
            self.rec.disconnect()  # viewer's sink may hold it up: then the exit closes it
        usage = resource.getrusage(resource.RUSAGE_SELF)
        self.log.info("logged %d messages, dropped %d (the bridge behind), skipped %d repeats "
                      "(a tick's message sent again by the lockstep), in %.1f s of CPU",
                      self.recorder.messages, sum(self.dropped.values()), self.copies,
                      usage.ru_utime + usage.ru_stime)


if __name__ == "__main__":
    RerunBridge.main()
