"""An agent process's face to the outside: the flags every agent takes, the config they
give, its exit codes and command line, its memory, and who holds an agent's name on the
network."""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from tendril import config, keys
from tendril.messages import AgentInfo, BadPayload, decode

if TYPE_CHECKING:
    import zenoh


EXIT_FATAL = 2
"""The exit code of an agent that a restart cannot help (a full disk, a journal that cannot
be resumed, a namesake already live): the launcher does not restart it."""


class NameTaken(RuntimeError):
    """Another agent of this name is live on the arm."""


def config_of(args: argparse.Namespace) -> config.Config:
    """The config an agent's command line gives: --config, then each --set, then --secure;
    ConfigError naming the file or the key."""
    return config.load_set(args.config, args.set,
                           {"security.enabled": True} if args.secure else None)


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags every agent takes (and the launcher passes on)."""
    parser.add_argument("--arm", help="arm name, the key prefix tendril/<arm>/ (default: arm0)")
    parser.add_argument("--connect", metavar="ENDPOINT",
                        help="Zenoh router endpoint (default: tcp/127.0.0.1:7447)")
    parser.add_argument("--config", metavar="FILE", help="TOML config file (default: paper values)")
    parser.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                        help="override one config value, as launch.py's --set does, e.g. "
                        "--set motors.port=/dev/ttyUSB1 (repeatable; VALUE is TOML)")
    parser.add_argument("--mode", choices=("peer", "client"),
                        help="Zenoh session mode (default: peer)")
    parser.add_argument("--log-level", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    parser.add_argument("--name", help="agent name, when running a second instance")
    parser.add_argument("--secure", action="store_true",
                        help="secure mode (docs/security.md): TLS to a tls/ router as this "
                        "agent's identity, with this machine's files of security.dir")
    parser.add_argument("--run-dir", default="runs/standalone", metavar="DIR",
                        help="folder for the files this agent writes, its journal among them "
                        "(default: %(default)s)")
    parser.add_argument("--join-at", type=int, metavar="TICK",
                        help="take part in a running lockstep from this tick (default: tick 0, "
                        "or arbiter.join_ahead_ticks after the newest tick handled when the "
                        "episode has begun); refused if a stage has handled it already")
    parser.add_argument("--launched", action="store_true",
                        help="started by the launcher, which names each line's process: log "
                        "lines hold the time of day, and the agent's name only when composed")
    parser.add_argument("--restarts", type=int, default=0, metavar="N",
                        help="how many times the launcher has started this agent again, for "
                        "`tendril top` (default: 0)")
    parser.add_argument("--drop", metavar="AGENT:KEY@TICK,...", default="",
                        help="fault injection, for tests of the lockstep's healing: leave out "
                        "the first sending of these messages, as a lossy link would "
                        "(tendril.lockstep.drops_of)")
    parser.add_argument("--resume", action="store_true",
                        help="after a crash: replay this agent's journal in --run-dir and go "
                        "on where it was (the launcher restarts agents so); without it the "
                        "journal starts afresh")


def resident_mb() -> float:
    """The process's resident memory, MB, from /proc (Linux); 0 elsewhere."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
    except (OSError, IndexError, ValueError):
        return 0.0
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def command_line() -> str:
    """This process's command as one would type it again: `python -m MODULE ARGS` (the
    zygote's children too, whose `sys.argv` it sets so)."""
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    argv = ["python", "-m", spec.name, *sys.argv[1:]] if spec else sys.orig_argv
    return shlex.join(argv)


def holder(session: zenoh.Session, arm: str, name: str, attempts: int = 5) -> str:
    """Who holds agent `name` of `arm`, as its info says: "pid P on host H": another
    session's answer (the asking agent answers to its name too), asked again while a
    session that has just joined does not know the holder's queryable yet."""
    import zenoh

    me = str(session.zid())
    for _ in range(attempts):
        for reply in session.get(keys.agent_info(name).on(arm), timeout=2.0,
                                 target=zenoh.QueryTarget.ALL):  # not only the nearest
            if reply.replier_id is not None and str(reply.replier_id.zid) == me:
                continue
            if (info := info_in(reply)) is not None:  # the key asked names `name`
                return f"pid {info.pid} on host {info.host}"
        time.sleep(0.5)
    return "its info does not answer"


def info_in(reply: zenoh.Reply) -> AgentInfo | None:
    """The AgentInfo of a reply, if it holds one naming the agent of the key it answered on:
    an agent's identity is never taken from the payload alone (secure mode's access control
    lets it answer only on its own key)."""
    try:
        info = decode(AgentInfo, reply.ok.payload.to_bytes())
    except (AttributeError, BadPayload):  # an error reply, or no info
        return None
    return info if info.name == keys.agent_in(str(reply.ok.key_expr)) else None
