"""`tendril set KEY VALUE`: change a config value while the agents run."""

from __future__ import annotations

import argparse
import dataclasses
import sys
import threading
import time

import zenoh

from tendril import config, keys
from tendril.cli import HELP_FORMAT, UsageError
from tendril.cli.agents import list_agents
from tendril.messages import BadPayload, ParamChanged, ParamSet, decode, encode

HELP = """\
Change a config value while the agents run, for the agents that take it: each agent says
which keys it reads afresh whenever it uses them (`tunable` in `tendril info AGENT`). The
value is checked as the config file's would be; each agent that takes the key logs the
change (`log/<agent>`, with the tick in lockstep) and answers on `param/changed`: both are
in a recording (`launch.py --record`). It prints each answer; it exits 1 when no live
agent takes the key (naming the keys they take) or one refused the value.

A change in lockstep lands at whatever tick the agent is at: an episode changed by hand is
not the same episode as the seed's.

    tendril set controller.restore_mm 3        the constant resistance, while reaching too
    tendril set controller.strategy off        the resistance strategy
    tendril set arbiter.max_rate_mm_per_s 10   the goals' rate limit
"""


def complete_config_keys(prefix: str, **_: object) -> list[str]:
    """Shell completion (argcomplete) of a dotted config key."""
    defaults = config.Config()
    return [dotted for section in dataclasses.fields(defaults)
            for field in dataclasses.fields(getattr(defaults, section.name))
            if (dotted := f"{section.name}.{field.name}").startswith(prefix)]


def register(verbs: argparse._SubParsersAction, network: argparse.ArgumentParser) -> None:
    s = verbs.add_parser("set", help="change a config value while the agents run",
                         parents=[network], description=HELP, formatter_class=HELP_FORMAT)
    key = s.add_argument("key", help="dotted config key, e.g. controller.restore_mm")
    key.completer = complete_config_keys  # argcomplete: the config's keys
    s.add_argument("value", help="the new value in TOML (a bare word is a string)")
    s.add_argument("--timeout", type=float, default=2.0,
                   help="seconds to wait for the agents' answers (default: %(default)s)")
    s.set_defaults(run=_set, prepare=_prepare)


def _prepare(args: argparse.Namespace) -> None:
    try:
        config.value_of(args.cfg, args.key)
    except config.ConfigError as e:
        raise UsageError(f"{e}: give a dotted key of the config, e.g. controller.restore_mm "
                         "(the tables and keys are those of the launcher's config.toml)") from None


def _set(session: zenoh.Session, args: argparse.Namespace) -> int:
    """Put the ParamSet, and take the answers of the live agents that list the key as
    tunable, for up to --timeout."""
    live = list_agents(session, args.arm, args.timeout)
    takers = {a.name for a in live if args.key in a.tunable}
    if not takers:
        tunable = sorted({f"{k} ({a.name})" for a in live for k in a.tunable})
        print(f"tendril: no live agent on arm {args.arm} takes {args.key} while it runs; they "
              f"take: {', '.join(tunable) or 'nothing'} (between the episodes of --episodes "
              "the agents start again: once `tendril agents` lists the one that takes it, "
              "try again)", file=sys.stderr)
        return 1
    answers: dict[str, ParamChanged] = {}
    all_in = threading.Event()

    def heard(sample: zenoh.Sample) -> None:
        try:
            answer = decode(ParamChanged, sample.payload.to_bytes())
        except BadPayload:
            return
        if answer.key == args.key and answer.agent in takers:
            answers[answer.agent] = answer
            if set(answers) == takers:
                all_in.set()

    subscriber = session.declare_subscriber(keys.PARAM_CHANGED.on(args.arm), heard)
    session.put(keys.PARAM_SET.on(args.arm),
                encode(ParamSet(t=time.time(), key=args.key, value=args.value)))
    all_in.wait(args.timeout)
    subscriber.undeclare()
    for name in sorted(takers):
        answer = answers.get(name)
        if answer is None:
            print(f"{name}: no answer within {args.timeout:g} s")
        elif answer.refused:
            print(f"{name}: refused {args.key} = {args.value}: {answer.refused}")
        else:
            print(f"{name}: {args.key} = {answer.value} (was {answer.was})")
    taken = all(name in answers and not answers[name].refused for name in takers)
    return 0 if taken else 1
