"""`tendril agents` and `tendril info AGENT`: the live agents and their AgentInfo."""

from __future__ import annotations

import argparse
import json
import sys

import msgspec
import zenoh

from tendril import keys
from tendril.cli import HELP_FORMAT
from tendril.messages import AgentInfo, Message, as_dict
from tendril.process import info_in

AGENTS_HELP = """\
List the live agents (those holding their liveliness token) with their info: pid,
host, dropped payloads, the keys each publishes and the key expressions it subscribes.
An agent live but not answering its info query shows pid -1.

    tendril agents
    tendril agents --json --connect tcp/192.168.1.10:7447
"""
INFO_HELP = """\
Show one live agent's info (AgentInfo): its pid and host, its Zenoh session's id, the
keys it publishes, the key expressions it subscribes, the payloads it dropped. Exits 1
when no agent of that name is live (the live ones are listed).

    tendril info arbiter
    tendril info knowledge --json
"""


def list_agents(session: zenoh.Session, arm: str, timeout_s: float = 1.0,
                priority: zenoh.Priority = zenoh.Priority.DEFAULT) -> list[AgentInfo]:
    """Every live agent's info, by name; a live agent that does not answer gets pid -1. An
    info is taken only from the key of the agent it names. The info query goes at
    `priority`."""
    live = sorted(
        keys.agent_in(str(reply.ok.key_expr))
        for reply in session.liveliness().get(f"{keys.prefix(arm)}/{keys.AGENTS_ANY}",
                                              timeout=timeout_s)
        if reply.ok is not None
    )
    infos = {}
    for reply in session.get(keys.AGENT_INFO_ANY.on(arm), timeout=timeout_s,
                             priority=priority):
        if (info := info_in(reply)) is not None:
            infos[info.name] = info
    return [
        infos.get(name)
        or AgentInfo(name=name, pid=-1, host="?", publishes=(), subscribes=(), dropped_payloads=0)
        for name in live
    ]


def takes(agent: AgentInfo, key: keys.Key) -> bool:
    """Whether `agent` subscribes to `key`: one of its key expressions intersects it."""
    return any(zenoh.KeyExpr(expr).intersects(key.expr) for expr in agent.subscribes)


def gives(agent: AgentInfo, key: keys.Key) -> bool:
    """Whether `agent` publishes on `key`: one of its keys is in it."""
    return any(zenoh.KeyExpr(key.expr).intersects(expr) for expr in agent.publishes)


def register(verbs: argparse._SubParsersAction, network: argparse.ArgumentParser) -> None:
    a = verbs.add_parser("agents", help="list the live agents and what they publish",
                         parents=[network], description=AGENTS_HELP, formatter_class=HELP_FORMAT)
    a.add_argument("--timeout", type=float, default=1.0,
                   help="seconds to wait for answers (default: %(default)s)")
    a.add_argument("--json", action="store_true", help="print JSON")
    a.set_defaults(run=_agents)
    i = verbs.add_parser("info", help="one live agent's info: pid, host, keys, drops",
                         parents=[network], description=INFO_HELP, formatter_class=HELP_FORMAT)
    i.add_argument("agent", help="the agent's name, e.g. arbiter (tendril agents lists them)")
    i.add_argument("--timeout", type=float, default=1.0,
                   help="seconds to wait for its answer (default: %(default)s)")
    i.add_argument("--json", action="store_true", help="print JSON")
    i.set_defaults(run=_info)


def _agents(session: zenoh.Session, args: argparse.Namespace) -> int:
    agents = list_agents(session, args.arm, args.timeout)
    if args.json:
        print(json.dumps([as_dict(a) for a in agents], indent=2))
        return 0
    if not agents:
        print(f"no live agents on arm {args.arm} at {args.connect}")
        return 0
    for a in agents:
        print(f"{a.name:<16} pid {a.pid:<7} host {a.host:<12} dropped {a.dropped_payloads}")
        print(f"    publishes:  {', '.join(a.publishes) or '-'}")
        print(f"    subscribes: {', '.join(a.subscribes) or '-'}")
    return 0


def _info(session: zenoh.Session, args: argparse.Namespace) -> int:
    agents = list_agents(session, args.arm, args.timeout)
    info = next((a for a in agents if a.name == args.agent), None)
    where = f"on arm {args.arm} at {args.connect}"
    if info is None:
        live = ", ".join(a.name for a in agents) or "none (is the launcher running there?)"
        print(f"tendril: no live agent {args.agent!r} {where}; live: {live}", file=sys.stderr)
        return 1
    if info.pid < 0:
        print(f"tendril: agent {args.agent!r} is live {where} but did not answer its info "
              f"query within {args.timeout:g} s: try again with a longer --timeout",
              file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(as_dict(info), indent=2))
        return 0
    shown = [f for f in msgspec.structs.fields(AgentInfo)
             if f.name not in Message.__struct_fields__ and f.name != "name"]
    width = max(len(f.name) for f in shown) + 2
    print(info.name)
    for field in shown:
        value = getattr(info, field.name)
        text = (", ".join(value) or "-") if isinstance(value, tuple) else str(value)
        print(f"    {field.name.replace('_', ' ') + ':':<{width}}{text}")
    return 0
