"""Reaching, after plants' tropism: the reaching phase (paper III.C(ii), IV.D). The best
configuration the knowledge agent knows is reached against the chosen strategy's
resistance, and the episode reported."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Generator
from typing import TypeVar

import numpy as np
import zenoh

from agents.bend import bend_of
from agents.knowledge import HISTORY_PAGE, NO_TARGET, UNTIL_WAIT_S
from agents.surface import (
    PLAN_DIRECTIONS,
    Planner,
    SensedSurface,
    held_backbone,
    sensed_points,
    touching_bend,
)
from tendril import keys
from tendril.agent import Agent, Ask, on
from tendril.messages import (
    AgentInfo,
    BadPayload,
    BendCmd,
    EpisodeResult,
    KnowledgeHistory,
    KnowledgeRecord,
    Phase,
    Proximity,
    ResistMode,
    SimTruth,
    decode,
)
from tendril.pacing import Pacer

SOURCE = "reach"
KNOWLEDGE = "knowledge"
"""The agent whose answer of `knowledge/best` counts."""
INFO_TIMEOUT_S = 5.0
KNOWLEDGE_ATTEMPTS = 3
"""Asks of the knowledge agent before the episode fails; each waits up to UNTIL_WAIT_S + 5 s,
so a knowledge agent that is restarted, or paused for a while, still answers."""
RETRY_S = 1.0
ARRIVE_TICKS = 200
"""Ticks the sensed surface's goal is held before the episode is judged: one across the
workspace from where exploration ended takes the servos up to 2 s (100 ticks) after the
approach."""
Plan = Generator[BendCmd | Ask, Proximity | list[zenoh.Reply], None]
"""The reaching: one command per reading, or an ask of the knowledge agent, whose replies
it is sent back."""
Asking = Generator[Ask, list[zenoh.Reply], "T"]
T = TypeVar("T")


def towards(start: BendCmd, goal: BendCmd, fraction: float) -> BendCmd:
    """The bend `fraction` of the way from `start` to `goal`, turning the short way round."""
    turn = math.remainder(goal.direction_rad - start.direction_rad, 2.0 * math.pi)
    return BendCmd(direction_rad=start.direction_rad + fraction * turn,
                   amplitude_mm=start.amplitude_mm + fraction * (goal.amplitude_mm -
                                                                  start.amplitude_mm),
                   source=SOURCE)


class Reach(Agent):
    """Tropism: go to the best known configuration, then grow toward the stimulus."""

    publishes = (keys.BEND_CMD, keys.RESIST_MODE, keys.PHASE, keys.EPISODE_RESULT)
    tunable = ("controller.strategy", "controller.restore_mm")
    plan: Plan | None = None
    planner: Planner | None = None
    """The sensed surface's bodies, made as the agent starts (agents/surface.py)."""
    resisting = False
    """Whether the reaching's resistance mode is out (it goes with the reaching's start)."""
    finished = False
    explored_until = -1
    explored: BendCmd = BendCmd(direction_rad=0.0, amplitude_mm=0.0, source=SOURCE)
    truth: SimTruth | None = None
    started_wall: float | None = None
    asking = False
    """The plan waits for the knowledge agent's answer."""
    planned_t = 0.0
    """Wall time the plan last went on after an answer: on the wall clock, a reading taken
    before it (queued while the plan was asked and made) is one the plan has not seen the
    arm move for."""
    pacer: Pacer
    """The plan's ticks at each reading; on the wall clock, from the first after it was
    made (docs/protocol.md, Changes from the design)."""

    def setup(self) -> None:
        self.pacer = Pacer(self.cfg.sim.tick_s)
        self.planner = Planner(self.cfg) if self.cfg.controller.reach_goal == \
            "sensed_surface" else None

    def teardown(self) -> None:
        if self.planner is not None:
            self.planner.close()

    @on(keys.BEND_CMD)
    def remember(self, cmd: BendCmd) -> None:
        if cmd.source != SOURCE:
            self.explored = cmd

    @on(keys.SIM_TRUTH)
    def observe_truth(self, truth: SimTruth) -> None:
        """Only for the report: the controller itself never sees the truth."""
        self.truth = truth

    @on(keys.PHASE)
    def begin(self, phase: Phase) -> None:
        if phase.phase == "reach" and self.plan is None and not self.finished:
            self.plan = self.reaching(phase.tick)
            self.explored_until = phase.tick
            next(self.plan)

    @on(keys.SENSOR_PROXIMITY)
    def step(self, reading: Proximity) -> Generator[Ask, list[zenoh.Reply], None]:
        """The plan's command for this reading; its asks of the knowledge agent go to the
        network meanwhile (the tick waits for their answers, nothing else does)."""
        if self.started_wall is None:
            self.started_wall = time.monotonic()
        if self.plan is None or 0 <= reading.tick <= self.explored_until or self.asking \
                or (reading.tick < 0 and reading.t < self.planned_t):
            return  # in lockstep, the tick that ended exploration is circumnutation's; on
            # the wall clock, the readings taken while the plan was made go by
        wanted = None
        try:
            for _ in range(self.pacer.ticks(reading.tick, reading.t)):
                wanted = self.plan.send(reading)
                if isinstance(wanted, Ask):
                    wanted = yield from self.answered(wanted)
                    break
        except StopIteration:
            self.plan, self.finished = None, True
            return
        if wanted is not None:
            self.publish(keys.BEND_CMD, wanted)

    def answered(self, ask: Ask) -> Generator[Ask, list[zenoh.Reply], BendCmd]:
        """The plan's first command, once its asks are answered; the plan's ticks start
        again at the next reading."""
        while isinstance(ask, Ask):
            self.asking = True
            replies = yield ask
            self.asking = False
            ask = self.plan.send(replies)
            self.planned_t = time.time()
        self.pacer.restart()
        return ask

    def reaching(self, explored_until: int) -> Plan:
        """One command per tick; each `yield` of a command returns the next sensor
        reading, each of an ask its replies.

        "After the exploratory phase has completed, the controller searches through its
        knowledge base to find the configuration that has the least distance with the
        external stimulus. Then it applies the corresponding bending configuration ... we
        also investigate the effect on the curvature by activating the resistance to the
        bending." Here: ask `knowledge/best`, switch the resistance to the chosen strategy,
        move the bend smoothly to the goal (`goal`), then report the episode. On the wall
        clock the ticks are counted on the readings' time (`Pacer`)."""
        c = self.cfg.controller
        reading = yield  # primed by begin()
        try:
            best = yield from self.best_known(explored_until)
            points = (yield from self.sensed(explored_until)) if best is not None and (
                c.reach_goal == "sensed_surface" or c.growth) else np.empty((0, 3))
        except KnowledgeUnavailable as e:
            self.log.error("%s; the episode failed", e)
            self.report(None, reading, failure=str(e))
            return
        goal = None if best is None else self.goal(best, points)
        if goal is None:
            self.log.info("nothing was sensed while exploring: the target is not observable")
            self.report(None, reading)
            return
        self.resist()
        start = self.explored
        if c.approach_from == "straight":
            straight = BendCmd(direction_rad=start.direction_rad, amplitude_mm=0.0,
                               source=SOURCE)
            for i in range(1, c.approach_steps + 1):
                reading = yield towards(start, straight, i / c.approach_steps)
            start = BendCmd(direction_rad=goal.direction_rad, amplitude_mm=0.0, source=SOURCE)
        for i in range(1, c.approach_steps + 1):
            reading = yield towards(start, goal, i / c.approach_steps)
        if c.reach_goal == "best_record":
            for _ in range(c.settle_ticks):
                reading = yield goal
            final = (yield from self.grow(goal, reading, SensedSurface(points, self.cfg.robot))
                     ) if c.growth else goal
            for _ in range(c.settle_ticks):
                reading = yield final
        else:
            for _ in range(ARRIVE_TICKS):
                reading = yield goal
        self.report(best, reading)

    def goal(self, best: KnowledgeRecord, points_mm: np.ndarray) -> BendCmd | None:
        """The bend to reach (`controller.reach_goal`). With "best_record", the paper's, the
        one the arm was in when it sensed best (its motor pulls, read back as a bend), not
        the command of that moment, which the servos were still following
        (`controller.read_back`; the paper applies that command: the paper profile,
        tendril/profiles/paper.toml); growth (`grow`) follows. With "sensed_surface", the
        default and beyond the paper (agents/surface.py), the least bend, held against the
        resistance, that touches the surface the whole exploration sensed (the records from
        `knowledge/history`), held ARRIVE_TICKS, with no growth after it."""
        c = self.cfg.controller
        if c.reach_goal == "best_record":
            direction, amplitude = bend_of(np.asarray(best.motor_pull_mm), self.cfg.robot) \
                if c.read_back else (best.direction_rad, best.amplitude_mm)
            self.log.info("best known: %.1f mm at direction %.1f deg, amplitude %.2f mm (%s)",
                          best.sensed_mm, math.degrees(direction), amplitude,
                          "read back from its pulls" if c.read_back else "as stored")
        else:
            touch = touching_bend(points_mm, self.cfg, self.planner.bodies(self.cfg))
            if touch is None:
                return None
            direction, amplitude = touch.direction_rad, touch.amplitude_mm
            self.log.info("sensed surface: %d points; the least bend touching it: direction "
                          "%.1f deg, amplitude %.2f mm, clearance %.1f mm", len(points_mm),
                          math.degrees(direction), amplitude, touch.clearance_mm)
        return BendCmd(direction_rad=direction, amplitude_mm=amplitude, source=SOURCE)

    def grow(self, goal: BendCmd, reading: Proximity, surface: SensedSurface
             ) -> Generator[BendCmd, Proximity, BendCmd]:
        """Tropism: grow from the best record toward the surface the exploration sensed,
        one step at a time to the neighbouring bend (a growth step of amplitude, or a
        plan direction round) whose body, held against the resistance, the arm model
        brings closest to it; until it touches, no neighbour comes closer, or a sensor
        senses contact (`controller.growth`; the paper's text names no such step). The bend
        it stops at."""
        c = self.cfg.controller
        turn = 2.0 * math.pi / PLAN_DIRECTIONS
        bend = (goal.direction_rad, goal.amplitude_mm)

        def clearance_mm(direction_rad: float, amplitude_mm: float) -> float:
            return float(surface.clearance_mm(held_backbone(direction_rad, amplitude_mm,
                                                            self.cfg)))

        clearance = clearance_mm(*bend)
        while clearance > 0.0 and (reading.sensed_mm is None
                                   or reading.sensed_mm > c.contact_mm):
            direction, amplitude = bend
            neighbours = [(direction + turn, amplitude), (direction - turn, amplitude),
                          *((direction, a) for a in (amplitude + c.growth_step_mm,
                                                      amplitude - c.growth_step_mm)
                            if 0.0 <= a <= c.reach_amplitude_max_mm)]
            nearer, to = min((clearance_mm(*n), n) for n in neighbours)
            if nearer >= clearance:
                break
            clearance, bend = nearer, to
            for _ in range(c.growth_ticks):
                reading = yield BendCmd(direction_rad=bend[0], amplitude_mm=bend[1],
                                        source=SOURCE)
        return BendCmd(direction_rad=bend[0], amplitude_mm=bend[1], source=SOURCE)

    def sensed(self, until_tick: int) -> Asking[np.ndarray]:
        """The sensed surface of the explored records up to `until_tick`
        (agents/surface.py)."""
        records = yield from self.explored_records(until_tick)
        explored = [r for r in records if r.phase == "explore"]
        return sensed_points(explored, self.cfg.robot, self.cfg.sensors)

    def best_known(self, until_tick: int) -> Asking[KnowledgeRecord | None]:
        """The explored configuration with the least sensed distance (knowledge/best),
        as the knowledge agent's session answers it; None when it sensed nothing.
        KnowledgeUnavailable when it gave no answer, KNOWLEDGE_ATTEMPTS times."""
        selector = f"{keys.KNOWLEDGE_BEST.on(self.arm)}?phase=explore;until={until_tick}"
        return (yield from self.ask_knowledge(selector, best_of_reply))

    def explored_records(self, until_tick: int) -> Asking[list[KnowledgeRecord]]:
        """Every record up to `until_tick` (knowledge/history, page by page), as the
        knowledge agent's session answers it; asked after `best_known`, whose answer waits
        until that tick is recorded."""
        records: list[KnowledgeRecord] = []
        while True:
            selector = (f"{keys.KNOWLEDGE_HISTORY.on(self.arm)}?to={until_tick};"
                        f"skip={len(records)}")
            page = yield from self.ask_knowledge(selector, history_of_reply)
            records += page
            if len(page) < HISTORY_PAGE:
                return records

    def ask_knowledge(self, selector: str, parse: Callable[[zenoh.Reply], T]) -> Asking[T]:
        """The knowledge agent's answer to `selector`, as `parse` takes it, asked up to
        KNOWLEDGE_ATTEMPTS times, RETRY_S apart; KnowledgeUnavailable when it gave none to
        take. Only the answer of the knowledge agent's session counts (`knowledge_zid`,
        compared with each reply's `replier_id`); any other is left out and said. Without
        one the episode ends as failed ("knowledge unavailable"), which is not a result
        about reaching: a missing answer is an error."""
        why = ""
        for attempt in range(1, KNOWLEDGE_ATTEMPTS + 1):
            after_s = RETRY_S if attempt > 1 else 0.0
            try:
                knowledge = yield from self.knowledge_zid(after_s)
                timeout_s = UNTIL_WAIT_S + 5.0
                replies = yield Ask(selector, timeout_s)
                return taken(replies, knowledge, parse, timeout_s)
            except NoAnswer as e:
                why = str(e)
                self.log.warning("%s, ask %d of %d: %s", selector.split("?")[0], attempt,
                                 KNOWLEDGE_ATTEMPTS, why)
        raise KnowledgeUnavailable(f"knowledge unavailable: {why}")

    def knowledge_zid(self, after_s: float) -> Asking[str]:
        """The Zenoh id of the knowledge agent's session: the `zid` of its info, from an
        answer sent by that very session, asked `after_s` from now; NoAnswer when no one or
        more than one session answers so."""
        claims = set()
        replies = yield Ask(keys.agent_info(KNOWLEDGE).on(self.arm), INFO_TIMEOUT_S, after_s)
        for reply in replies:
            try:
                info = decode(AgentInfo, reply.ok.payload.to_bytes()) if reply.ok else None
            except BadPayload:
                continue
            if info is not None and info.zid == replier(reply):
                claims.add(info.zid)
        if len(claims) != 1:
            raise NoAnswer(f"agents/{KNOWLEDGE}/info: " + (
                f"{len(claims)} sessions answer as the knowledge agent" if claims
                else f"no answer from the knowledge agent within {INFO_TIMEOUT_S:g} s"))
        return claims.pop()

    def resist(self) -> None:
        c = self.cfg.controller
        self.publish(keys.RESIST_MODE, ResistMode(mode=c.strategy, restore_mm=c.restore_mm))
        self.resisting = True

    def retuned(self, key: str) -> None:
        """A new strategy or restore while reaching goes to the resistance at once."""
        if self.resisting and not self.finished:
            self.resist()

    def report(self, best: KnowledgeRecord | None, reading: Proximity,
               failure: str = "") -> None:
        c = self.cfg.controller
        final = self.truth.distance_mm if self.truth is not None else None
        sensed = reading.sensed_mm
        reached = (final if final is not None else (sensed if sensed is not None else math.inf)
                   ) <= c.contact_mm
        result = EpisodeResult(
            strategy=c.strategy, reached=best is not None and reached,
            best_sensed_mm=None if best is None else best.sensed_mm,
            final_distance_mm=final, ticks=max(self.tick, 0),
            wall_s=time.monotonic() - (self.started_wall or time.monotonic()), failure=failure)
        self.log.info("episode done: %s", result.describe())
        self.publish(keys.PHASE, Phase(phase="done"))
        self.publish(keys.EPISODE_RESULT, result)


class NoAnswer(Exception):
    """One ask of the knowledge agent brought no answer to take."""


def taken(replies: list[zenoh.Reply], knowledge: str, parse: Callable[[zenoh.Reply], T],
          timeout_s: float) -> T:
    """The knowledge agent's reply among `replies`, as `parse` takes it; NoAnswer says why
    there is none to take."""
    foreign = 0
    for reply in replies:
        if replier(reply) != knowledge:
            foreign += 1
            continue
        return parse(reply)
    if foreign:
        raise NoAnswer(f"{foreign} answers, none from the knowledge agent's session "
                       f"{knowledge}; left out")
    raise NoAnswer(f"no answer within {timeout_s:.0f} s")


class KnowledgeUnavailable(RuntimeError):
    """The knowledge agent gave no answer, however often asked."""


def best_of_reply(reply: zenoh.Reply) -> KnowledgeRecord | None:
    """The record of a `knowledge/best` reply; None when no target was sensed."""
    if reply.ok is None:
        why = reply.err.payload.to_string()
        if why.startswith(NO_TARGET):
            return None
        raise NoAnswer(f"it answered: {why}")
    try:
        return decode(KnowledgeRecord, reply.ok.payload.to_bytes())
    except BadPayload as e:
        raise NoAnswer(f"it answered a bad record: {e}") from None


def history_of_reply(reply: zenoh.Reply) -> tuple[KnowledgeRecord, ...]:
    """The records of a `knowledge/history` reply."""
    if reply.ok is None:
        raise NoAnswer(f"it answered: {reply.err.payload.to_string()}")
    try:
        return decode(KnowledgeHistory, reply.ok.payload.to_bytes()).records
    except BadPayload as e:
        raise NoAnswer(f"it answered a bad history: {e}") from None


def replier(reply: zenoh.Reply) -> str:
    """The Zenoh id of the session that sent `reply`, "" when unknown."""
    return str(reply.replier_id.zid) if reply.replier_id is not None else ""


if __name__ == "__main__":
    Reach.main()
