"""A zygote: one process that has imported what the agents import, and forks each agent's
process from itself (`python -m tendril.zygote FD`, which the launcher starts: `Zygote`).
Every agent is still an OS process of its own (its memory, session and lifetime its own);
it only skips the half second of importing numpy, Zenoh and the rest that eight agents
starting at once would otherwise spend, on two cores, before tick 0."""

from __future__ import annotations

import contextlib
import ctypes
import importlib
import json
import os
import runpy
import select
import signal
import socket
import subprocess
import sys
import threading
import warnings
from collections.abc import Sequence
from pathlib import Path

import setproctitle

PRELOAD = ("numpy", "zenoh", "msgspec", "tendril.runtime", "tendril.compose",
           "tendril.kinematics", "sim.__main__", "agents.circumnutation", "agents.bend",
           "agents.resist", "agents.knowledge", "agents.reach", "agents.arbiter")
"""What every agent imports, or most: the Rerun bridge imports the Rerun SDK itself."""
FORKED = {"sim", "agents.circumnutation", "agents.bend", "agents.resist", "agents.knowledge",
          "agents.reach", "agents.arbiter", "agents.rerun_bridge", "tendril.compose"}
"""The modules the launcher forks from the zygote; any other (a user's, `--add`) starts as
a process of its own, with its own imports."""
REAP_S = 0.05
MAX_REQUEST = 1 << 20


PRCTL = getattr(ctypes.CDLL(None), "prctl", None)
"""Linux's prctl (None elsewhere), looked up at import: a child forked from a process with
threads may call it, but not load a library."""
PR_SET_PDEATHSIG = 1


def die_with_parent(sig: int = signal.SIGHUP) -> None:
    """In a child, before exec: `sig` when its parent dies (Linux prctl; elsewhere
    nothing). An agent takes SIGHUP when its launcher dies: it stops without leaving the
    lockstep, for a restarted launcher to resume it."""
    if PRCTL is not None:
        PRCTL(PR_SET_PDEATHSIG, sig)


class Forked:
    """An agent's process forked by the zygote, as much of `subprocess.Popen` as the
    launcher uses: `pid`, `stdout` (its output, text), `poll`, `wait`, `returncode`."""

    def __init__(self, pid: int, stdout_fd: int) -> None:
        self.pid = pid
        self.stdout = os.fdopen(stdout_fd, "r", buffering=1, errors="replace")
        self.returncode: int | None = None
        self.ended = threading.Event()

    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        if not self.ended.wait(timeout):
            raise subprocess.TimeoutExpired(f"pid {self.pid}", timeout or 0.0)
        return self.returncode

    def _exited(self, code: int) -> None:
        self.returncode = code
        self.ended.set()


class Zygote:
    """The launcher's side: starts the zygote, asks it for children, hears their exits.

    They talk over a Unix socket: a request is one JSON line (the module to run as
    `python -m` would, its arguments, environment and folder) with the child's output pipe
    passed along (SCM_RIGHTS); the answer is the child's pid; every child's exit is
    reported with its exit code, as a waiting parent would see it."""

    def __init__(self) -> None:
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "tendril.zygote", str(theirs.fileno())],
            pass_fds=[theirs.fileno()], stdin=subprocess.DEVNULL,
            env={**os.environ, "OPENBLAS_NUM_THREADS": "1"}, start_new_session=True,
            preexec_fn=lambda: die_with_parent(signal.SIGKILL))
        theirs.close()
        self.sock = ours
        self.file = ours.makefile("r")
        self.children: dict[int, Forked] = {}
        self.lock = threading.Lock()
        self.answers: list[int] = []
        self.answered = threading.Condition(self.lock)
        self.reader = threading.Thread(target=self._read, name="zygote", daemon=True)
        self.reader.start()

    def spawn(self, module: str, args: Sequence[str], env: dict[str, str], cwd: Path
              ) -> Forked:
        """`python -m module args...` forked from the zygote; RuntimeError if it is gone."""
        read, write = os.pipe()
        request = json.dumps({"module": module, "args": list(args), "env": env,
                              "cwd": str(cwd)}).encode() + b"\n"
        with self.lock:
            try:
                socket.send_fds(self.sock, [request], [write])
            except OSError as e:
                os.close(read)
                raise RuntimeError(f"the zygote is gone ({e})") from None
            finally:
                os.close(write)
            if not self.answered.wait_for(lambda: self.answers or self.proc.poll() is not None,
                                          30.0) or not self.answers:
                os.close(read)
                raise RuntimeError("the zygote did not fork the agent")
            pid = self.answers.pop(0)
            child = self.children[pid] = Forked(pid, read)
        return child

    def _read(self) -> None:
        for line in self.file:
            message = json.loads(line)
            with self.lock:
                if "pid" in message:
                    self.answers.append(message["pid"])
                    self.answered.notify_all()
                elif (child := self.children.get(message["exit"])) is not None:
                    child._exited(message["code"])
        with self.lock:  # the zygote died: so did its children (SIGHUP), as far as we know
            for child in self.children.values():
                if child.returncode is None:
                    child._exited(-signal.SIGHUP)
            self.answered.notify_all()

    def close(self) -> None:
        """The zygote gone (its children are not: they end as their launcher ends them)."""
        if self.proc.poll() is not None:
            return
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)
        self.proc.terminate()
        self.proc.wait()


def serve(fd: int) -> None:
    """The zygote: import PRELOAD, then fork a child per request, and report each exit. It
    ends when the launcher closes its socket (or dies), not on a terminal's Ctrl-C."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, lambda *_: os._exit(0))
    for module in PRELOAD:
        importlib.import_module(module)
    sock = socket.socket(fileno=fd)
    children: set[int] = set()
    buffer = b""
    while True:
        ready, _, _ = select.select([sock], [], [], REAP_S)
        for pid, code in _reaped(children):
            sock.sendall(json.dumps({"exit": pid, "code": code}).encode() + b"\n")
        if not ready:
            continue
        data, fds, _, _ = socket.recv_fds(sock, MAX_REQUEST, 4)
        if not data:
            return  # the launcher is gone
        buffer += data
        while b"\n" in buffer:
            line, buffer = buffer.split(b"\n", 1)
            pid = _fork(json.loads(line), fds.pop(0), sock)
            children.add(pid)
            sock.sendall(json.dumps({"pid": pid}).encode() + b"\n")


def _reaped(children: set[int]) -> list[tuple[int, int]]:
    done = []
    for pid in list(children):
        got, status = os.waitpid(pid, os.WNOHANG)
        if got:
            children.discard(pid)
            done.append((pid, os.waitstatus_to_exitcode(status)))
    return done


def _fork(request: dict, output: int, sock: socket.socket) -> int:
    """A child running `request`'s module as `python -m` would, its output on `output`.
    It runs in a session of its own (its process group, for the launcher's signals), takes
    SIGHUP when the zygote dies, which dies with the launcher, and shows in `ps` as
    `python -m MODULE ARGS` (setproctitle): as a launcher's own child would."""
    pid = os.fork()
    if pid:
        os.close(output)
        return pid
    code = 1
    try:
        sock.close()
        os.setsid()
        die_with_parent(signal.SIGHUP)
        os.dup2(output, 1)
        os.dup2(output, 2)
        os.close(output)
        os.environ.update(request["env"])
        os.chdir(request["cwd"])
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGCHLD):
            signal.signal(sig, signal.SIG_DFL)
        sys.argv = [request["module"], *request["args"]]
        setproctitle.setproctitle(" ".join([sys.executable, "-m", *sys.argv]))  # for ps
        warnings.filterwarnings("ignore", ".* found in sys.modules after import of package",
                                RuntimeWarning)  # it was: the zygote imported it
        runpy.run_module(request["module"], run_name="__main__", alter_sys=True)
        code = 0
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except BaseException:
        import traceback

        traceback.print_exc()
    finally:
        with contextlib.suppress(Exception):
            sys.stdout.flush()
            sys.stderr.flush()
        os._exit(code)


if __name__ == "__main__":
    serve(int(sys.argv[1]))
