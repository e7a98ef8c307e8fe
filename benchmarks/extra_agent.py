"""A user's agent for the benchmarks, as one added from another machine would be: a
lockstep stage that answers every reading with a pull of its own (zero), which the
arbiter waits for and adds.

    python -m benchmarks.extra_agent --name extra1 --connect E --arm A
"""

from __future__ import annotations

import argparse

from tendril import config, keys
from tendril.agent import Agent, on
from tendril.behaviour import agent_name
from tendril.messages import MOTORS, Proximity, Pull


class Extra(Agent):
    """Answer every proximity reading with a zero pull on pull/<name>."""

    def __init__(self, cfg: config.Config, args: argparse.Namespace) -> None:
        self.pull_key = keys.pull(args.name or agent_name(Extra))
        self.publishes = (self.pull_key,)  # its key is its name's, known only now
        super().__init__(cfg, args)

    @on(keys.SENSOR_PROXIMITY)
    def answer(self, reading: Proximity) -> None:
        self.publish(self.pull_key, Pull(pull_mm=(0.0,) * MOTORS))


if __name__ == "__main__":
    Extra.main()
