"""Tele-operation: bend the arm by hand from the keyboard, for trying the real arm on the
bench; `tendril teleop --help` (tendril/cli/teleop.py) says how to run it."""

from __future__ import annotations

import contextlib
import math
import os
import sys
import termios
import threading
import tty
from collections.abc import Callable

from tendril import keys
from tendril.agent import Agent, Fatal, every
from tendril.messages import BendCmd

SOURCE = "teleop"
TURN_RAD = math.radians(15.0)
STEP_MM = 0.5
SEND_S = 0.1
"""How often the bend is sent, changed or not: the bend behaviour's newest is this one's."""
KEYS = {"\x1b[D": "left", "a": "left", "\x1b[C": "right", "d": "right", "\x1b[A": "up",
        "w": "up", "\x1b[B": "down", "s": "down", " ": "straight", "q": "quit", "\x03": "quit"}


class Teleop(Agent):
    """The bend a person steers with the keyboard, from a terminal: left/right or a/d turn
    it by 15 degrees, up/down or w/s change its amplitude by 0.5 mm within [0,
    controller.reach_amplitude_max_mm], space straightens, q or Ctrl-C leaves (straight)."""

    publishes = (keys.BEND_CMD,)
    direction_rad = 0.0
    amplitude_mm = 0.0
    keyboard: Keyboard | None = None

    def setup(self) -> None:
        self.keyboard = Keyboard(self.press)
        self.keyboard.start()
        self.say("teleop: arrows or a/d w/s steer, space straightens, q leaves")

    def press(self, key: str) -> None:
        """One key from the keyboard's thread; each change is printed on its line, and the
        bend is sent by `send`, on the agent's."""
        top = self.cfg.controller.reach_amplitude_max_mm
        if key == "left":
            self.direction_rad = (self.direction_rad + TURN_RAD) % (2 * math.pi)
        elif key == "right":
            self.direction_rad = (self.direction_rad - TURN_RAD) % (2 * math.pi)
        elif key == "up":
            self.amplitude_mm = min(self.amplitude_mm + STEP_MM, top)
        elif key == "down":
            self.amplitude_mm = max(self.amplitude_mm - STEP_MM, 0.0)
        elif key == "straight":
            self.amplitude_mm = 0.0
        elif key == "quit":
            self.amplitude_mm = 0.0
            self.stop()
            return
        self.say(f"direction {math.degrees(self.direction_rad):5.1f} deg, amplitude "
                 f"{self.amplitude_mm:4.1f} mm")

    @every(SEND_S, out=keys.BEND_CMD)
    def send(self) -> BendCmd:
        """The bend, standing in for the controller's behaviours: the bend behaviour turns
        it into agonist pulls and the arbiter into goals, clipped and rate-limited as every
        goal is; so nothing else may command a bend (no circumnutation, knowledge or
        reach)."""
        return BendCmd(t=self.now(), direction_rad=self.direction_rad,
                       amplitude_mm=self.amplitude_mm, source=SOURCE)

    def teardown(self) -> None:
        if self.keyboard is None:
            return
        self.keyboard.restore()
        self.publish(keys.BEND_CMD, BendCmd(t=self.now(), direction_rad=self.direction_rad,
                                            amplitude_mm=0.0, source=SOURCE))

    @staticmethod
    def say(line: str) -> None:
        print(line, end="\r\n", flush=True)  # raw mode: a bare \n does not return the carriage


class Keyboard(threading.Thread):
    """Keys from the terminal in raw mode, one name of KEYS at a time, to `press`."""

    def __init__(self, press: Callable[[str], None]) -> None:
        super().__init__(name="keyboard", daemon=True)
        self.press = press
        self.fd = sys.stdin.fileno()
        if not os.isatty(self.fd):
            raise Fatal("the keyboard is read from a terminal: run `tendril teleop` in one")
        self.saved = termios.tcgetattr(self.fd)
        tty.setraw(self.fd)

    def run(self) -> None:
        pending = ""
        while chunk := os.read(self.fd, 16).decode(errors="ignore"):
            pending += chunk
            while pending:
                name = next((k for k in KEYS if pending.startswith(k)), None)
                if name is None and pending.startswith("\x1b") and len(pending) < 3:
                    break  # the rest of an arrow's sequence is on its way
                pending = pending[len(name):] if name else pending[1:]
                if name:
                    self.press(KEYS[name])

    def restore(self) -> None:
        with contextlib.suppress(termios.error):
            termios.tcsetattr(self.fd, termios.TCSADRAIN, self.saved)


if __name__ == "__main__":
    Teleop.main()
