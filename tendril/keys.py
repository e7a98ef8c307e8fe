"""Every key expression of the network in one place (docs/protocol.md, section Keys).

Keys here are relative to the arm's prefix `tendril/<arm>/`; `Key.on(arm)` gives
the full expression. Each key names the message type its payloads carry.
"""

from __future__ import annotations

from dataclasses import dataclass

from tendril import messages as m

ROOT = "tendril"


@dataclass(frozen=True)
class Key:
    """A relative key expression and the message its payloads decode to."""

    expr: str
    message: type[m.Message]
    queryable: bool = False
    """A queryable answers on it; nothing is published on it."""

    def on(self, arm: str) -> str:
        return f"{ROOT}/{arm}/{self.expr}"

    def relative(self, full_key: str, arm: str) -> str:
        """`full_key` without the arm prefix."""
        return full_key.removeprefix(f"{ROOT}/{arm}/")


def prefix(arm: str) -> str:
    return f"{ROOT}/{arm}"


CLOCK = Key("clock", m.Clock)
MOTOR_GOAL = Key("motor/goal", m.MotorGoal)
MOTOR_STATE = Key("motor/state", m.MotorState)
SENSOR_PROXIMITY = Key("sensor/proximity", m.Proximity)
SIM_TRUTH = Key("sim/truth", m.SimTruth)
SIM_DISTURB = Key("sim/disturb", m.SimDisturb)
BEND_CMD = Key("bend/cmd", m.BendCmd)
PULL_ANY = Key("pull/*", m.Pull)
RESIST_MODE = Key("resist/mode", m.ResistMode)
PHASE = Key("phase", m.Phase)
ESTOP = Key("estop", m.Estop)
EPISODE_RESULT = Key("episode/result", m.EpisodeResult)
LOG_ANY = Key("log/*", m.Log)
TICK_DONE_ANY = Key("tick/*", m.TickDone)
AGENT_INFO_ANY = Key("agents/*/info", m.AgentInfo, queryable=True)
AGENT_EPISODE_ANY = Key("agents/*/episode", m.AgentInfo, queryable=True)
AGENT_JOIN_ANY = Key("agents/*/join", m.JoinAnswer, queryable=True)
"""Every agent's queryable of the lockstep's joins (docs/protocol.md, Lockstep, 8): a
JoinAsk in the query, a JoinAnswer in the reply."""

AGENTS_ANY = "agents/*"
"""Liveliness tokens of the live agents, one per agent."""

ALL = (CLOCK, MOTOR_GOAL, MOTOR_STATE, SENSOR_PROXIMITY, SIM_TRUTH, SIM_DISTURB, BEND_CMD,
       PULL_ANY, RESIST_MODE, PHASE, ESTOP, EPISODE_RESULT, LOG_ANY, TICK_DONE_ANY, AGENT_INFO_ANY,
       AGENT_EPISODE_ANY, AGENT_JOIN_ANY)


KNOWLEDGE_RECORD = Key("knowledge/record", m.KnowledgeRecord)
"""Each record as the knowledge agent stores it; in lockstep the simulator's tick waits
for it, so the world moves on only once the tick is in the knowledge base."""
KNOWLEDGE_BEST = Key("knowledge/best", m.KnowledgeRecord, queryable=True)
"""Queryable: the record of least sensed distance (`?phase=P;until=N`, both optional)."""
KNOWLEDGE_HISTORY = Key("knowledge/history", m.KnowledgeHistory, queryable=True)
"""Queryable: the stored records (`?from=A;to=B;skip=K`, all optional)."""

ALL = (*ALL, KNOWLEDGE_RECORD, KNOWLEDGE_BEST, KNOWLEDGE_HISTORY)


PARAM_SET = Key("param/set", m.ParamSet)
"""A config value changed while the agents run (`tendril set`); the agents that take the
key (AgentInfo `tunable`) answer on PARAM_CHANGED."""
PARAM_CHANGED = Key("param/changed", m.ParamChanged)

ALL = (*ALL, PARAM_SET, PARAM_CHANGED)


EXPERIMENT_NEXT = Key("experiment/next", m.TrialSpec, queryable=True)
"""Queryable of an experiment's runner, under `tendril/<experiment>/` as an arm's keys are
under `tendril/<arm>/`: the next trial for the asking worker (`?worker=W`), or an error
`wait` (every trial is out; one may come back) or `done`."""
EXPERIMENT_RESULT = Key("experiment/result", m.TrialResult)
"""A worker's result of a trial."""
EXPERIMENT_KEYS = (EXPERIMENT_NEXT, EXPERIMENT_RESULT)
"""The keys with a message under an experiment's namespace."""
EXPERIMENT_WORKERS = "experiment/workers"
"""Under it, the liveliness token of each worker (`experiment/workers/<worker>`): a trial
whose worker's token goes away is handed out again."""


def pull(behaviour: str) -> Key:
    """The key a behaviour publishes its tendon-pull contribution on."""
    return Key(f"pull/{behaviour}", m.Pull)


def log(agent: str) -> Key:
    return Key(f"log/{agent}", m.Log)


def tick_done(agent: str) -> Key:
    """The key an agent says on that it has sent everything of a tick (tendril.lockstep)."""
    return Key(f"tick/{agent}", m.TickDone)


def agent(name: str) -> str:
    """The liveliness token an agent holds while it lives."""
    return f"agents/{name}"


def agent_in(key_expr: str) -> str:
    """The agent an `agents/<name>/...` key (full or relative) names: who answered on it, a
    reader's word for its identity, never the payload's alone (secure mode's access control
    lets an agent answer only on its own)."""
    return key_expr.split("agents/", 1)[1].split("/", 1)[0]


def agent_info(name: str) -> Key:
    return Key(f"agents/{name}/info", m.AgentInfo)


def agent_episode(name: str) -> Key:
    """The queryable an agent begins a new episode on (EpisodeBegin, its query's payload),
    answered with its AgentInfo once it is live in it."""
    return Key(f"agents/{name}/episode", m.AgentInfo, queryable=True)


def agent_join(name: str) -> Key:
    """The queryable an agent answers joins on (AGENT_JOIN_ANY)."""
    return Key(f"agents/{name}/join", m.JoinAnswer, queryable=True)


def publisher_token(agent_name: str, key: Key) -> str:
    """The liveliness token an agent holds for each key it publishes: who is live on a key,
    for the tools (`tendril hz`); the lockstep's members are its joins (docs/protocol.md,
    Lockstep, 8)."""
    return f"agents/{agent_name}/pub/{key.expr}"


def for_key(relative_key: str) -> Key | None:
    """The declared key whose expression matches `relative_key`, for tools such as echo."""
    parts = relative_key.split("/")
    for key in ALL:
        pattern = key.expr.split("/")
        same_length = len(pattern) == len(parts)
        if same_length and all(p in ("*", q) for p, q in zip(pattern, parts, strict=True)):
            return key
    return None
