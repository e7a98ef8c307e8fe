"""A relay agent for the benchmarks: every MotorGoal heard on one key is sent on the next,
decoded and encoded by the Agent base on the way, as a behaviour's hop.

    TENDRIL_BENCH_RELAY=bench/0,bench/1 python -m benchmarks.relay --arm A --connect E"""

from __future__ import annotations

import os

from tendril.agent import Agent, on
from tendril.keys import Key
from tendril.messages import MotorGoal

RELAY_ENV = "TENDRIL_BENCH_RELAY"
"""The relay's keys, `HEARD,SENT`: from the environment because a behaviour's keys are fixed
where its class is written; the benchmark chains several relays, each on its own pair."""
HEARD, SENT = os.environ.get(RELAY_ENV, "bench/0,bench/1").split(",")


class Relay(Agent):
    """Send on the next key every goal heard."""

    @on(Key(HEARD, MotorGoal), out=Key(SENT, MotorGoal))
    def relay(self, goal: MotorGoal) -> MotorGoal:
        return goal


if __name__ == "__main__":
    Relay.main()
