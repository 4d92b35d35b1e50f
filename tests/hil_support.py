"""Shared pieces of the hardware-path tests: an emulated Due in a subprocess, a short scenario, a client.

Every read has a timeout and every subprocess is killed by its fixture's
finaliser, so a hung pty cannot hang the suite.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import queue
import subprocess
import sys
import threading
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENARIO_TICKS = 30


def env(tmp):
    """Environment for subprocesses: this tree first, and a JAX compilation cache shared by the session."""
    return {**os.environ, "PYTHONPATH": ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""),
            "JAX_COMPILATION_CACHE_DIR": os.path.join(str(tmp), "jax-cache"),
            "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"}


def write_scenario(directory) -> str:
    """The built-in Table IV set 1 scenario, shortened to 3 s (30 periods)."""
    with open(os.path.join(ROOT, "jaxauv", "data", "table4_set1.toml")) as fh:
        text = fh.read()
    assert "duration_s = 60.0" in text
    path = os.path.join(str(directory), "short.toml")
    with open(path, "w") as fh:
        fh.write(text.replace("duration_s = 60.0", f"duration_s = {SCENARIO_TICKS / 10}"))
    return path


@functools.lru_cache(maxsize=4)
def world(scenario_path):
    """The host side's compiled stages for a scenario (once per test session)."""
    import numpy as np

    from jaxauv import io
    from jaxauv.cli import _gains
    from jaxauv.hil.models import World

    vehicle, scenario, seed = io.load_scenario_with_seed(scenario_path)
    w = World(vehicle, _gains(None, float(np.asarray(scenario.control_period))), scenario, seed)
    w.warm_up()
    return w


def require_pty():
    """Skip, naming what is missing, where the system has no pseudo-terminals."""
    import pytest

    try:
        a, b = os.openpty()
    except OSError as exc:
        pytest.skip(f"the emulated Due needs pseudo-terminals: os.openpty() failed ({exc}); mount /dev/pts")
    os.close(a)
    os.close(b)


class DueProcess:
    """``jaxauv virtual-due`` in a subprocess; its JSON lines collected by a reader thread."""

    def __init__(self, scenario, tmp, *extra):
        require_pty()
        self.proc = subprocess.Popen([sys.executable, "-m", "jaxauv.cli", "virtual-due", "--scenario", scenario,
                                      *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     env=env(tmp), cwd=ROOT)
        self.lines = queue.Queue()
        self.log = []
        self.port = None
        self._port_ready = threading.Event()
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()
        self.stderr = []
        self._te = threading.Thread(target=lambda: self.stderr.extend(self.proc.stderr), daemon=True)
        self._te.start()

    def _read(self):
        for line in self.proc.stdout:
            if line.startswith("port: "):
                self.port = line.split(" ", 1)[1].strip()
                self._port_ready.set()
                continue
            try:
                obj = json.loads(line)
            except ValueError:
                continue
            self.log.append(obj)
            self.lines.put(obj)

    def wait_port(self, timeout=240.0) -> str:
        if not self._port_ready.wait(timeout):
            raise TimeoutError(f"virtual-due printed no port within {timeout} s: {''.join(self.stderr)[-2000:]}")
        return self.port

    def drain(self):
        while True:
            try:
                self.lines.get_nowait()
            except queue.Empty:
                return

    def wait(self, predicate, timeout=10.0):
        """The first JSON line (from now on) for which predicate holds; TimeoutError otherwise."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"no matching line from virtual-due in {timeout} s; last: {self.log[-3:]}")
            try:
                obj = self.lines.get(timeout=left)
            except queue.Empty:
                continue
            if predicate(obj):
                return obj

    def event(self, name, timeout=10.0):
        return self.wait(lambda o: o.get("event") == name, timeout)

    def close(self):
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)


class Client:
    """A minimal host over a real serial open of the pty (pyserial), for the failsafe tests."""

    def __init__(self, port, baud=115200):
        from jaxauv.hil.link import Link, open_port

        self.link = Link(open_port(port, baud))
        self.seq = 0

    def wait(self, cls, timeout=5.0, predicate=lambda m: True):
        m = self.link.wait_for(lambda m: isinstance(m, cls) and predicate(m), timeout)
        if m is None:
            raise TimeoutError(f"no {cls.__name__} within {timeout} s")
        return m

    def command(self, duty=0.5, seq=None):
        from jaxauv.hil import protocol as P

        if seq is None:
            self.seq += 1
            seq = self.seq
        self.link.send(P.Command(seq=seq, armed=True, duty=(duty,) * 7))
        return time.monotonic()

    def close(self):
        self.link.close()


@contextlib.contextmanager
def running_due(scenario, base, *args):
    """A virtual-due process whose port is up, closed (and killed) however the block ends."""
    proc = DueProcess(scenario, base, *args)
    try:
        proc.wait_port()
        yield proc
    finally:
        proc.close()
