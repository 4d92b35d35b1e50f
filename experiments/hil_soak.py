"""The real-time host loop against the emulated Due over a pty, and lockstep HIL against simulate.

    python experiments/hil_soak.py [--minutes M] [--lockstep-s S] [--normal-priority] [--json]

1. Soak: ``jaxauv virtual-due`` in its own process (real time, 10 Hz), the
   host loop (:class:`jaxauv.hil.host.HostLoop`, tethered mode: the
   simulation's estimator and controller on the readings from the wire) in
   this one, for M minutes of the built-in Table IV set 1 scenario.  Reports
   missed deadlines (a COMMAND written after the next period's deadline),
   tick jitter (lateness of each tick's start against its monotonic
   deadline), controller latency (tick start to COMMAND written: decode,
   estimator, controller, encode, write) and SENSORS-to-COMMAND time,
   frames rejected, stale-SENSORS ticks and the Due's failsafe events.
2. Lockstep: the emulated Due with ``--lockstep`` and the host in lockstep
   over S seconds of the same scenario; the Due's true trajectory against
   ``simulate`` of the same scenario and seed (max |difference| in position
   and attitude).

Timing is the host machine's: on a shared machine the scheduler's wake-up
latency is most of the jitter.
"""

import argparse
import json
import os
import queue
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import jax  # noqa: E402

from jaxauv import io, simulate  # noqa: E402
from jaxauv.cli import _gains  # noqa: E402
from jaxauv.hil.host import HostLoop  # noqa: E402
from jaxauv.hil.link import Link, open_port  # noqa: E402
from jaxauv.hil.models import World  # noqa: E402


def _scenario(directory, seconds):
    with open(os.path.join(ROOT, "jaxauv", "data", "table4_set1.toml")) as fh:
        text = fh.read()
    path = os.path.join(directory, f"soak_{seconds:g}s.toml")
    with open(path, "w") as fh:
        fh.write(text.replace("duration_s = 60.0", f"duration_s = {seconds:g}"))
    return path


class _Due:
    def __init__(self, scenario, *extra):
        env = {**os.environ, "PYTHONPATH": ROOT}
        self.proc = subprocess.Popen([sys.executable, "-m", "jaxauv.cli", "virtual-due", "--scenario", scenario,
                                      *extra], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)
        self.log, self.q = [], queue.Queue()
        first = self.proc.stdout.readline()
        if not first.startswith("port: "):
            raise RuntimeError(f"virtual-due did not start: {first!r}")
        self.port = first.split(" ", 1)[1].strip()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            try:
                obj = json.loads(line)
            except ValueError:
                continue
            self.log.append(obj)
            self.q.put(obj)

    def wait_disconnected(self, timeout=10):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                if self.q.get(timeout=0.1).get("event") == "disconnected":
                    return
            except queue.Empty:
                pass

    def close(self):
        self.proc.kill()
        self.proc.wait(10)


def _world(path):
    vehicle, scenario, seed = io.load_scenario_with_seed(path)
    w = World(vehicle, _gains(None, float(np.asarray(scenario.control_period))), scenario, seed)
    w.warm_up()
    return w


def _policy(pid):
    return "SCHED_FIFO" if os.sched_getscheduler(pid) == os.SCHED_FIFO else "normal"


def soak(minutes, tmp, realtime=True):
    path = _scenario(tmp, 60.0)
    due = _Due(path, *(["--realtime"] if realtime else []))
    load0 = os.getloadavg()[0]
    try:
        world = _world(path)
        link = Link(open_port(due.port))
        try:
            loop = HostLoop(world, link, mode="tethered", duration=minutes * 60.0, out_dir=tmp,
                            port_name=due.port, status=open(os.devnull, "w"), realtime=realtime)
            code = loop.run()
            due_policy = _policy(due.proc.pid)
        finally:
            link.close()
        due.wait_disconnected()
        stats = loop.stats()
        due_failsafes = [o for o in due.log if o.get("event") == "failsafe"]
        return {"minutes": minutes, "exit": code, "periods": stats["periods"],
                "host_scheduling": stats["scheduling"], "due_scheduling": due_policy,
                "load_avg_1min": [round(load0, 2), round(os.getloadavg()[0], 2)],
                "missed_deadlines": stats["missed_deadlines"],
                "tick_jitter_ms": stats["tick_jitter_ms"], "controller_latency_ms": stats["controller_latency_ms"],
                "sensors_to_command_ms": stats["sensors_to_command_ms"],
                "frames_rejected_host": stats["frames"]["rejected"],
                "frames_rejected_due": None if stats["device"] is None else stats["device"]["rejected"],
                "stale_sensor_ticks": stats["stale_sensor_ticks"], "due_failsafe_events": len(due_failsafes)}
    finally:
        due.close()


def lockstep(seconds, tmp):
    path = _scenario(tmp, seconds)
    due = _Due(path, "--lockstep")
    try:
        world = _world(path)
        link = Link(open_port(due.port))
        try:
            loop = HostLoop(world, link, mode="tethered", lockstep=True, out_dir=tmp, port_name=due.port,
                            status=open(os.devnull, "w"))
            code = loop.run()
        finally:
            link.close()
        due.wait_disconnected()
    finally:
        due.close()
    vehicle, scenario, seed = io.load_scenario_with_seed(path)
    traj = simulate(vehicle, world.gains, scenario, key=jax.random.key(seed))
    ref = np.asarray(traj.eta, np.float64)
    eta = np.array([o["eta"] for o in due.log if "tick" in o and o["tick"] < scenario.ticks])
    eta = eta[-scenario.ticks:]
    return {"seconds": seconds, "exit": code, "periods": len(eta),
            "max_position_diff_m": float(np.max(np.abs(eta[:, :3] - ref[:, :3]))),
            "max_attitude_diff_deg": float(np.degrees(np.max(np.abs(eta[:, 3:] - ref[:, 3:])))),
            "final_pitch_deg": float(np.degrees(ref[-1, 4])), "final_yaw_deg": float(np.degrees(ref[-1, 5]))}


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=1.0, help="soak length (default 1)")
    p.add_argument("--lockstep-s", type=float, default=30.0, help="lockstep comparison length (default 30)")
    p.add_argument("--normal-priority", action="store_true",
                   help="run the host loop and the emulated Due at normal priority (default: SCHED_FIFO where "
                        "permitted, as a HIL host and the real Due run)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = {"lockstep": lockstep(args.lockstep_s, tmp),
               "soak": soak(args.minutes, tmp, realtime=not args.normal_priority)}
    if args.json:
        print(json.dumps(out, indent=2))
        return
    ls, s = out["lockstep"], out["soak"]
    print(f"lockstep HIL vs simulate, {ls['seconds']:g} s ({ls['periods']} periods): max |dpos| "
          f"{ls['max_position_diff_m']:.3g} m, max |datt| {ls['max_attitude_diff_deg']:.3g} deg")
    j, c, r = s["tick_jitter_ms"], s["controller_latency_ms"], s["sensors_to_command_ms"]
    print(f"soak {s['minutes']:g} min ({s['periods']} periods): missed deadlines {s['missed_deadlines']}, "
          f"tick jitter median {j['median']:.3f} ms p99 {j['p99']:.3f} ms max {j['max']:.2f} ms")
    print(f"  controller latency median {c['median']:.3f} ms p99 {c['p99']:.3f} ms max {c['max']:.2f} ms; "
          f"SENSORS->COMMAND p99 {r['p99']:.3f} ms")
    print(f"  frames rejected host {s['frames_rejected_host']} / Due {s['frames_rejected_due']}, stale-SENSORS "
          f"ticks {s['stale_sensor_ticks']}, Due failsafe events {s['due_failsafe_events']}, exit {s['exit']}")
    print(f"  host {s['host_scheduling']}; Due {s['due_scheduling']}; load average {s['load_avg_1min'][0]} at the "
          f"start, {s['load_avg_1min'][1]} at the end")


if __name__ == "__main__":
    main()
