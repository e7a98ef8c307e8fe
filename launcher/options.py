"""The launcher's command line: its flags, the agents it picks (of the mode's, in
tendril.roster) and composes, and the config values its flags set (`python launch.py
--help`)."""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from launcher.roles import role
from tendril import config
from tendril.roster import MODES, MODULES


class LaunchError(RuntimeError):
    """The launch cannot go on; the message says which agent and why."""


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python launch.py",
        description="Run the tendril controller: a Zenoh router, every agent of the mode, "
        "one episode (explore, then reach) or several (--episodes), and a summary in "
        "<out>/summary.json with a figure in <out>/episode.png.",
    )
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--sim", action="store_const", const="sim", dest="mode",
                      help="run against the kinematic simulator")
    mode.add_argument("--hardware", action="store_const", const="hardware", dest="mode",
                      help="run the real arm: Dynamixel servos and VL53L0X sensors")
    p.add_argument("--emulate", action="store_true",
                   help="with --hardware, a dry run: the real drivers against emulated servos "
                   "(a pty, <out>/dynamixel.tty) and sensors (<out>/i2c.sock), which a digital "
                   "twin moves with the simulator's arm and targets; calibrated into "
                   "<out>/servos.toml, never your own calibration file")
    net = p.add_mutually_exclusive_group()
    net.add_argument("--listen", metavar="ENDPOINT",
                     help="start a router here (default: tcp/127.0.0.1:7447, with --secure "
                     "tls/127.0.0.1:7447; tcp/0.0.0.0:7447 lets other machines join)")
    net.add_argument("--connect", metavar="ENDPOINT",
                     help="join the router of another launcher instead of starting one")
    p.add_argument("--secure", action="store_true",
                   help="secure mode (docs/security.md): TLS with certificates both ways, a "
                   "password per agent and the router's access control, from the folder "
                   "security.dir written by `python -m tendril.security init`; every agent is "
                   "a client of the router (also: security.enabled = true in the config)")
    p.add_argument("--only", metavar="NAMES", help="run only these agents (comma-separated)")
    p.add_argument("--without", metavar="NAMES", help="run every agent but these")
    p.add_argument("--add", metavar="MODULES", default="",
                   help="extra agent modules to run, e.g. mylab.wiggle (comma-separated)")
    p.add_argument("--compose", metavar="NAMES", default="",
                   help="run these agents in one process, handing each other their messages "
                   "at once (tendril.compose; not with --secure); `all` is every agent but the "
                   "Rerun bridge (comma-separated)")
    p.add_argument("--wait-for", metavar="NAMES", default="",
                   help="lockstep: start the simulator only once these agents, run elsewhere "
                   "(another launcher, another machine), are live too, so that they take "
                   "part from tick 0 (comma-separated agent names)")
    p.add_argument("--config", metavar="FILE", help="TOML config (default: the paper's values)")
    p.add_argument("--profile", metavar="NAME", choices=config.profile_names(),
                   help="a named set of settings under --set's, from tendril/profiles/: "
                   "paper, the paper's controller as written (%(choices)s)")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                   help="override one config value, e.g. --set controller.rotations=4 "
                   "(repeatable; VALUE is TOML)")
    p.add_argument("--scenario", help="sim: scenario name in sim/scenarios/ or a TOML path")
    p.add_argument("--placement", metavar="NAME|INDEX",
                   help="sim: which placement of the scenario, by name (as the sim's log "
                   "prints it) or index from 0")
    p.add_argument("--seed", type=int, help="sim: random seed (sensor noise)")
    p.add_argument("--physics", choices=("kinematic", "mujoco"),
                   help="sim: the arm's model, kinematic (default, fast) or physical in MuJoCo "
                        "(gravity, dynamics, friction, contact; docs/physics.md)")
    p.add_argument("--strategy", choices=("off", "constant", "proportional"),
                   help="antagonist resistance while reaching (default: proportional)")
    p.add_argument("--realtime", action="store_true",
                   help="sim: run on the wall clock instead of in lockstep")
    p.add_argument("--arm", help="arm name, the key prefix tendril/<arm>/ (default: arm0)")
    p.add_argument("--out", metavar="DIR", help="run folder (default: runs/<run id>)")
    how = p.add_mutually_exclusive_group()
    how.add_argument("--overwrite", action="store_true",
                     help="empty the run folder first if it holds a previous run")
    how.add_argument("--resume", action="store_true",
                     help="go on with the episode in --out after this launcher (or its "
                     "machine) died: every agent replays its journal there and continues "
                     "where it was; the other launchers' agents wait for them")
    p.add_argument("--episodes", type=int, default=1,
                   help="stop after this many episode results; 0 runs until Ctrl-C "
                   "(default: %(default)s)")
    p.add_argument("--timeout", type=float, metavar="S",
                   help="give up when no episode result arrives within S seconds")
    p.add_argument("--drop", metavar="AGENT:KEY@TICK,...", default="",
                   help="fault injection, for tests of the lockstep's healing: the agents "
                   "leave out the first sending of these messages, as a lossy link would "
                   "(tendril.lockstep.drops_of)")
    p.add_argument("--stall", type=float, default=30.0, metavar="S",
                   help="lockstep: give up when no tick passes for S seconds, naming what the "
                   "stages wait for, or when tick 0 waits that long for --wait-for's agents "
                   "(default: %(default)s)")
    p.add_argument("--drop-lost", action="store_true",
                   help="lockstep: when a stall waits for an agent of another launcher or "
                   "machine gone without a word, let the stages drop it and go on (summary.json "
                   "says so in lost_members) instead of giving up")
    p.add_argument("--grace", type=float, default=2.0, metavar="S",
                   help="seconds between SIGTERM and SIGKILL on stop (default: %(default)s)")
    p.add_argument("--max-restarts", type=int, default=5,
                   help="restarts of one agent within --restart-window before giving up "
                   "(default: %(default)s)")
    p.add_argument("--restart-window", type=float, default=60.0, metavar="S",
                   help="(default: %(default)s)")
    p.add_argument("--rerun", choices=("save", "spawn", "serve", "connect", "off"),
                   help="the Rerun bridge: save <out>/recording.rrd only (default), also spawn "
                   "a native viewer, serve a web viewer, connect to a running viewer, or off")
    p.add_argument("--rerun-url", metavar="URL",
                   help="--rerun connect: the running viewer's gRPC URL; spawn and serve: "
                   "where the bridge's gRPC server listens, its host and port (default: "
                   "rerun+http://127.0.0.1:9876/proxy)")
    p.add_argument("--rerun-web-port", type=int, metavar="PORT",
                   help="the web viewer's HTTP port for --rerun serve (default: 9090); the page "
                   "and the gRPC server listen on --rerun-url's host: 127.0.0.1 this machine "
                   "only, 0.0.0.0 (the URL printed names this machine) other machines too")
    p.add_argument("--foxglove", action="store_true",
                   help="also run the Foxglove bridge: a Foxglove WebSocket server that Foxglove "
                   "or Lichtblick open live (Open connection, ws://127.0.0.1:8765): every key, "
                   "the arm in 3D, the tunable keys as parameters, estop")
    p.add_argument("--foxglove-port", type=int, metavar="PORT",
                   help="the Foxglove bridge's port (default: 8765)")
    p.add_argument("--record", action="store_true",
                   help="record every message of the arm's keys into <out>/network.mcap (MCAP, "
                   "which Foxglove and Rerun open), with the run's config, for `--replay` or "
                   "`tendril replay`")
    p.add_argument("--replay", metavar="FILE",
                   help="sim: play back the readings of a recorded lockstep episode (a "
                   "network.mcap of --record) into the behaviours, tick by tick, instead of "
                   "simulating the arm; with the recording's config unless --config is given "
                   "(--set changes it)")
    p.add_argument("--log-level", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    p.add_argument("--quiet", action="store_true", help="do not echo the agents' log lines")
    p.add_argument("--no-figure", action="store_true",
                   help="leave out <out>/episode.png (drawing it takes about a second of CPU "
                   "after each episode; for scripted runs of many)")
    return p.parse_args(argv)


def select(mode: str, only: str | None, without: str | None, add: str,
           foxglove: bool = False) -> dict[str, str]:
    """name -> module of the agents this launcher runs."""
    names = [*MODES[mode], *(["foxglove_bridge"] if foxglove else [])]
    for flag, given in (("--only", only), ("--without", without)):
        unknown = sorted(set(split_names(given)) - set(MODULES))
        if unknown:
            raise LaunchError(f"{flag}: unknown agent {', '.join(unknown)} "
                              f"(agents: {', '.join(MODULES)})")
    if only is not None:
        names = [n for n in names if n in split_names(only)]
    names = [n for n in names if n not in split_names(without)]
    chosen = {n: MODULES[n] for n in names}
    for module in split_names(add):
        chosen[module.rsplit(".", 1)[-1]] = module
    return chosen


def composition(given: str, agents: dict[str, str], last: str | None, secure: bool
                ) -> dict[str, str]:
    """name -> module of the agents to run in one process (--compose), the last to start
    (the simulator) last."""
    names = split_names(given)
    if not names:
        return {}
    if secure:
        raise LaunchError("--compose: composed agents share one session, and so one identity, "
                          "which the secure router's access control cannot tell apart; run "
                          "without --compose in secure mode")
    if names == ["all"]:
        names = [n for n in agents if not role(n).view]
    if unknown := sorted(set(names) - set(agents)):
        raise LaunchError(f"--compose: {', '.join(unknown)} not among the agents of this "
                          f"launcher ({', '.join(agents)})")
    if first := [n for n in names if role(n).first]:
        raise LaunchError(f"--compose: {first[0]} starts before the others and is composed "
                          f"with none; leave it out of --compose")
    ordered = sorted(names, key=lambda n: (n == last, list(agents).index(n)))
    return {n: agents[n] for n in ordered}


def settings_of(args: argparse.Namespace) -> dict[str, object]:
    """The config values the command line sets: --profile's, --set KEY=VALUE over them,
    and the shortcut flags."""
    try:
        settings = {**(config.profile(args.profile) if args.profile else {}),
                    **config.parse_settings(args.set)}
    except config.ConfigError as e:
        raise LaunchError(str(e)) from None
    placement = args.placement
    shortcuts = {"sim.scenario": args.scenario,
                 "sim.placement": int(placement) if placement and is_int(placement) else None,
                 "sim.seed": args.seed, "sim.physics": args.physics,
                 "controller.strategy": args.strategy,
                 "sim.lockstep": False if args.realtime else None,
                 "security.enabled": True if args.secure else None}
    settings.update({k: v for k, v in shortcuts.items() if v is not None})
    return settings


def is_int(text: str) -> bool:
    return text.strip().lstrip("+-").isdigit()


def split_names(names: str | None) -> list[str]:
    return [n.strip() for n in (names or "").split(",") if n.strip()]
