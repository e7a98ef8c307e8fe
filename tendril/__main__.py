# PYTHON_ARGCOMPLETE_OK
"""Network tools in the spirit of the ROS 2 CLI; `tendril VERB --help` says more, with
examples. `python -m tendril` is the same as `tendril`. For instance:

    tendril echo motor/goal          decoded messages, one JSON line each
    tendril estop [REASON]           stop the arm, latched until `estop --clear`
    tendril set controller.restore_mm 3      change a config value while the agents run

--arm, --connect and --config may come before or after the verb. Shell completion of the
verbs, flags, keys and config keys (argcomplete): eval "$(register-python-argcomplete
tendril)", in ~/.bashrc to keep it."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

import argcomplete

from tendril import bus, config
from tendril.cli import (
    HELP_FORMAT,
    UsageError,
    agents,
    echo,
    estop,
    hz,
    logs,
    network_flags,
    pub,
    reader_gone,
    record,
    schema,
    teleop,
    top,
)
from tendril.cli import set as set_verb


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tendril", description=__doc__,
                                     formatter_class=HELP_FORMAT)
    network_flags(parser, default=True)
    network = argparse.ArgumentParser(add_help=False)
    network_flags(network, default=False)
    parser.set_defaults(prepare=lambda args: None, offline=None, network=True)
    verbs = parser.add_subparsers(dest="command", required=True, metavar="VERB")
    for verb in (agents, schema, echo, hz, pub, estop, set_verb, record, teleop, top, logs):
        verb.register(verbs, network)
    argcomplete.autocomplete(parser)  # answers the shell's completion request, then exits
    args = parser.parse_args(argv)
    try:
        args.cfg = config.load(args.config)
        args.prepare(args)
    except (UsageError, config.ConfigError) as err:
        print(f"tendril: {err}", file=sys.stderr)
        return 2 if isinstance(err, UsageError) else 1
    session = None
    if args.network:  # not for a verb that reads files only (`tendril logs RUN_DIR`)
        try:
            session = bus.open_session(args.connect, "client", args.cfg.security)
        except bus.BusError as err:
            print(f"tendril: {err}" + (f" ({args.offline})" if args.offline else ""),
                  file=sys.stderr)
            if not args.offline:
                return 1
    try:
        return args.run(session, args)
    except KeyboardInterrupt:
        return 0
    except BrokenPipeError:
        reader_gone()  # the reader has what it wanted: `tendril hz KEY | head -3`
        return 0
    finally:
        if session is not None:
            session.close()


if __name__ == "__main__":
    sys.exit(main())
