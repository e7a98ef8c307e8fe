"""Composition: several agents in one process, as ROS 2's component containers run nodes
(`python -m tendril.compose agents.circumnutation agents.bend ... [agent flags]`, the
launcher's `--compose`; docs/protocol.md, Agents)."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from tendril import config
from tendril.agent import Agent
from tendril.behaviour import agent_name
from tendril.process import add_common_arguments, config_of
from tendril.runtime import serve


class ComposeError(ValueError):
    """A composition that cannot run; the message says what to change."""


def agent_class(module: str) -> type[Agent]:
    """The Agent class that `python -m module` runs: the one defined in the module (a
    package's in its `__main__`)."""
    try:
        imported = importlib.import_module(module)
        if imported.__spec__ is not None and imported.__spec__.submodule_search_locations:
            imported = importlib.import_module(f"{module}.__main__")
    except ImportError as e:
        raise ComposeError(f"cannot import agent module {module}: {e}") from None
    found = [v for v in vars(imported).values() if isinstance(v, type)
             and issubclass(v, Agent) and v.__module__ == imported.__name__]
    if len(found) != 1:
        raise ComposeError(f"module {module} defines {len(found)} Agent classes; composing "
                           f"takes a module that defines one")
    return found[0]


def parse_args(argv: Sequence[str] | None = None) -> tuple[list[type[Agent]],
                                                           argparse.Namespace]:
    first = argparse.ArgumentParser(add_help=False)
    first.add_argument("modules", nargs="*")
    modules = [m for m in first.parse_known_args(argv)[0].modules if not m.startswith("-")]
    classes = [agent_class(m) for m in modules]
    parser = argparse.ArgumentParser(
        prog="python -m tendril.compose",
        description="Run several agents in one process, on one Zenoh session, handing each "
        "other their messages at once (the launcher's --compose).")
    parser.add_argument("modules", nargs="+", metavar="MODULE",
                        help="agent modules, e.g. agents.bend; the simulator last")
    add_common_arguments(parser)
    for cls in classes:
        try:
            cls.add_arguments(parser)
        except argparse.ArgumentError as e:
            raise ComposeError(f"{cls.__module__} and another agent take the same flag "
                               f"({e}); run one of them in a process of its own") from None
    args = parser.parse_args(argv)
    names = [agent_name(c) for c in classes]
    if len(set(names)) != len(names):
        raise ComposeError(f"an agent listed twice: {', '.join(names)}")
    if args.name:
        raise ComposeError("--name names one agent; composed agents keep their own names")
    return classes, args


def main(argv: Sequence[str] | None = None) -> int:
    """Serve the agents listed, the simulator (the lockstep's clock, which starts the first
    tick) last. Each agent is the same class, with the same handlers, as when it runs alone.
    They share one Zenoh session and one lock (`tendril.runtime.serve`): what one publishes
    is handed at once to those of the process that subscribe to it, and put on Zenoh for
    every other process, so the bridge, `tendril echo` and agents elsewhere see the same
    network. In lockstep an episode is the same, tick for tick and byte for byte, composed
    or not: every stage still handles a tick once it has all of it (tendril.lockstep). Not
    in secure mode: the router's access control tells agents apart by their session's
    identity, and composed agents share one."""
    try:
        classes, args = parse_args(argv)
        cfg = config_of(args)
        if cfg.security.enabled:
            raise ComposeError("secure mode tells agents apart by their session's identity, "
                               "and composed agents share one: run each agent in its own "
                               "process (without --compose)")
    except (ComposeError, config.ConfigError) as e:
        print(f"tendril.compose: {e}", file=sys.stderr)
        return 2
    return serve([cls(cfg, args) for cls in classes], composed=True)


if __name__ == "__main__":
    sys.exit(main())
