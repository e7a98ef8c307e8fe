"""Beginning a new episode with agents that are running already (docs/protocol.md, Agents,
Episodes), in the same process, session and imports: a new episode costs a fraction of a
second, not a new process per agent."""

from __future__ import annotations

from collections.abc import Iterable

import zenoh

from tendril import keys
from tendril.messages import AgentInfo, BadPayload, EpisodeBegin, decode, encode

BEGIN_WAIT_S = 30.0
"""How long an agent may take to begin an episode (its set-up included: the MuJoCo arm's
model, a recording's file)."""


class EpisodeError(RuntimeError):
    """An agent did not begin the episode; the text says which and why."""


def begin(session: zenoh.Session, arm: str, names: Iterable[str], episode: int,
          config_text: str, run_dir: str, timeout_s: float = BEGIN_WAIT_S
          ) -> dict[str, AgentInfo]:
    """Ask every agent of `names` at once, on `agents/<name>/episode`, to begin episode
    `episode` of `arm` with the config `config_text` (TOML) and its files in `run_dir`; each
    one's info once all have begun it (each answers once it is live in it). EpisodeError
    naming the first that did not. The lockstep's clock (the simulator) is asked last, by a
    call of its own once every other agent has begun, as a launcher starts it last: its first
    tick must find every stage in the new episode."""
    payload = encode(EpisodeBegin(episode=episode, config=config_text, run_dir=run_dir))
    asked = {name: session.get(keys.agent_episode(name).on(arm), payload=payload,
                               timeout=timeout_s) for name in names}
    infos = {}
    for name, replies in asked.items():
        got = list(replies)
        if not got:
            raise EpisodeError(f"agent {name} of arm {arm} did not answer its episode query "
                               f"within {timeout_s:g} s: is it running?")
        reply = got[0]
        if reply.ok is None:
            raise EpisodeError(reply.err.payload.to_string())
        try:
            infos[name] = decode(AgentInfo, reply.ok.payload.to_bytes())
        except BadPayload as e:
            raise EpisodeError(f"agent {name} answered its episode query with {e}") from None
    return infos
