"""Processor in the loop: the firmware's own estimator and controller, built for the Cortex-M3 and run
under QEMU (``mps2-an385``), closing the loop with the plant and sensor models on the host.

    jaxauv pil [--scenario S.toml] [--gains G.json] [--duration S] --out DIR

Per control tick the host draws the sensor readings from the plant (the
simulator's own sensor model and noise stream, so the run is the same as
``jaxauv simulate``), sends SETPOINT and SENSORS frames over the emulated
UART, and drives the plant with the pump duties of the firmware's ACTUATORS
reply.  The host also runs the same estimator and controller in JAX beside
it (the "shadow", its parameters run-time arguments as in the golden run),
for the columns ACTUATORS does not carry (the per-axis commands, whether the
sonars gave a fix) and as a live check of the firmware: a duty that is not the
shadow's flow / Q_max to the bit is counted (``firmware_vs_jax_duty_mismatches``).
Where it is, the plant gets the shadow's flow, the flow that duty came from;
duty Q_max would lose the flow's last bits, which the closed loop can grow
into a trajectory apart from ``simulate``'s.

The image is built for the scenario (its gains header from
:func:`jaxauv.hil.export_c.firmware_header`), so the firmware's compiled-in
geometry and filter settings are the scenario's.  QEMU's serial port is a Unix
socket; QEMU is killed on every exit path.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import socket
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from . import protocol as P
from .messages import MODE, NO_ECHO, STATE

FIRMWARE_DIR = Path(__file__).resolve().parents[2] / "hardware" / "firmware"
TOOLS = ("make", "arm-none-eabi-gcc", "qemu-system-arm")


def missing_tools() -> list[str]:
    """Tools the processor-in-the-loop run needs that are not on PATH (and the firmware sources)."""
    missing = [t for t in TOOLS if shutil.which(t) is None]
    if not (FIRMWARE_DIR / "Makefile").exists():
        missing.append(f"firmware sources ({FIRMWARE_DIR})")
    return missing


def build_image(header_text: str, workdir: str) -> tuple[str, str]:
    """Build the mps2-an385 image with this gains header; returns ``(elf path, size output)``."""
    gains_dir = os.path.join(workdir, "gains")
    os.makedirs(gains_dir, exist_ok=True)
    with open(os.path.join(gains_dir, "jaxauv_gains.h"), "w") as fh:
        fh.write(header_text)
    build = os.path.join(workdir, "build")
    out = subprocess.run(["make", "-s", "-C", str(FIRMWARE_DIR), f"BUILD={build}", f"GAINS_DIR={gains_dir}", "m3"],
                         capture_output=True, text=True, timeout=180)
    if out.returncode != 0:
        raise RuntimeError(f"firmware build failed:\n{out.stdout}\n{out.stderr}")
    return os.path.join(build, "m3", "jaxauv_mps2.elf"), out.stdout


class Qemu:
    """``qemu-system-arm -M mps2-an385`` running an image, its UART on a Unix socket; a context manager."""

    def __init__(self, elf: str, workdir: str, *, boot_timeout: float = 20.0):
        self.sock_path = os.path.join(workdir, "uart.sock")
        self.log_path = os.path.join(workdir, "qemu.log")
        self._log = open(self.log_path, "wb")
        # -icount: the guest's clock counts its own instructions (1 ns each), not the host's time, so a
        # stall of a busy host cannot stretch the firmware's 300 ms failsafe as the firmware measures it
        cmd = ["qemu-system-arm", "-M", "mps2-an385", "-display", "none", "-monitor", "none", "-icount", "shift=0",
               "-serial", f"unix:{self.sock_path},server=on,wait=on", "-kernel", elf]
        if shutil.which("setpriv"):  # Linux: QEMU gets SIGKILL when this process dies, however it dies
            cmd = ["setpriv", "--pdeathsig", "KILL", *cmd]
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        self.sock = None
        try:
            deadline = time.monotonic() + boot_timeout
            while True:
                if self.proc.poll() is not None:
                    raise RuntimeError(f"qemu exited with status {self.proc.returncode}: {self._tail()}")
                try:
                    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                    s.connect(self.sock_path)
                    self.sock = s
                    break
                except OSError:
                    s.close()
                    if time.monotonic() > deadline:
                        raise RuntimeError("qemu's serial socket did not appear") from None
                    time.sleep(0.05)
        except BaseException:
            self.close()
            raise

    def _tail(self):
        try:
            return Path(self.log_path).read_text(errors="replace")[-500:]
        except OSError:
            return ""

    def close(self):
        if self.sock is not None:
            self.sock.close()
            self.sock = None
        if self.proc.poll() is None:
            self.proc.kill()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:  # pragma: no cover - a kill that does not take
                pass
        self._log.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class Link:
    """Frames over a connected socket: ``send(message)``, ``wait(pred, timeout)``."""

    def __init__(self, sock: socket.socket):
        self.sock = sock
        self.decoder = P.Decoder()
        self.pending: list = []
        self.log: list = []  # (host monotonic s, message) of everything received

    def send(self, message):
        self.sock.sendall(P.encode(message))

    def _read(self, timeout):
        self.sock.settimeout(max(timeout, 1e-3))
        try:
            data = self.sock.recv(4096)
        except socket.timeout:
            return
        if not data:
            raise ConnectionError("the firmware's serial port closed")
        now = time.monotonic()
        for m in self.decoder.feed(data):
            self.pending.append(m)
            self.log.append((now, m))

    def drain(self, settle=0.05):
        """Drop every message received so far and whatever arrives within ``settle`` seconds: what is
        waited for next answers what is sent next, not a frame queued while the host was busy."""
        end = time.monotonic() + settle
        while (left := end - time.monotonic()) > 0:
            self._read(left)
        self.pending.clear()

    def wait(self, pred, timeout=5.0):
        """The first pending message for which ``pred`` holds (the ones before it are dropped; ``log`` keeps all)."""
        deadline = time.monotonic() + timeout
        while True:
            for i, m in enumerate(self.pending):
                if pred(m):
                    del self.pending[:i + 1]
                    return m
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError("no reply from the firmware")
            self._read(left)


def _sensors_frame(seq, raw, range_lsb):
    ranges = np.asarray(raw.ranges, np.float64)
    echo = np.asarray(raw.echo)
    mm = tuple(int(NO_ECHO) if not e or not np.isfinite(r) else int(min(max(np.rint(r / range_lsb), 0), NO_ECHO - 1))
               for r, e in zip(ranges, echo))
    f = lambda x: tuple(float(v) for v in np.asarray(x, np.float32))  # noqa: E731
    return P.Sensors(seq=seq, due_time_ms=0, attitude_rad=f(raw.imu.attitude), rates_radps=f(raw.imu.rates),
                     accel_mps2=f(raw.imu.accel), imu_calibration=0xFF, imu_age_ms=0, range_mm=mm,
                     surge_mps=float(np.float32(raw.surge)), flags=2)


def run_pil(vehicle, gains, scenario, seed, workdir, *, failsafe=False, progress=None):
    """Run the scenario with the firmware in the loop.  Returns ``(trajectory, stats)``.

    With ``failsafe=True`` the SETPOINT stream stops after the last tick while SENSORS keep
    coming; ``stats["failsafe"]`` then has the firmware-clock time from its last accepted
    SETPOINT to the failsafe, whether the pumps stayed off with the stream back (latched) and
    whether ARM re-enabled them.
    """
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    from ..controller import controller_step
    from ..dynamics import PlantInput, plant_constants
    from .export_c import firmware_header, initial_states
    from ..plant import pipe_substeps, plant_init
    from ..simulate import Trajectory, scenario_wall
    from ..sensors import draw_noise, sensors_estimate, sensors_measure
    from ..sonar import wall_clearance

    header = firmware_header(vehicle, gains, scenario, seed, "pil")
    elf, sizes = build_image(header, workdir)
    key = jax.random.key(seed)
    params, ctrl, _, sens = initial_states(vehicle, gains, scenario, key)
    sensors, pipe = scenario.sensors, scenario.pipe
    dtype = vehicle.mass.dtype
    _, k_run = jax.random.split(key)
    noise = draw_noise(sensors, k_run, (scenario.ticks,), dtype)
    plant = plant_init(vehicle, scenario.eta0, scenario.nu0)
    setpoints = np.broadcast_to(np.asarray(scenario.setpoint, np.float32), (scenario.ticks, 5))
    consts = plant_constants(vehicle)
    wall = scenario_wall(vehicle, scenario)
    current, dt = scenario.current.astype(dtype), scenario.dt.astype(dtype)

    @eqx.filter_jit
    def _sense(params, sensors, pipe, sens, plant, noise_k, ctrl, sp):
        sens, raw = sensors_measure(sensors, sens, (plant, pipe), noise=noise_k)
        sens, (meas, info) = sensors_estimate(sensors, sens, raw, pipe)
        ctrl, flows = controller_step(params, ctrl, sp, meas, info.rate if params.uses_rate else None)
        clearance = wall_clearance(pipe, vehicle.radius, plant.eta, vehicle.length)
        return sens, raw, ctrl, meas, flows, info.fix_valid, clearance

    def sense(sens, plant, noise_k, ctrl, sp):
        # the controller's and the chain's parameters as run-time arguments, as the golden run has them:
        # closed over, XLA would fold them as constants (x / c -> x (1/c)) and the shadow would part
        # from the firmware in the last bits
        return _sense(params, sensors, pipe, sens, plant, noise_k, ctrl, sp)

    @eqx.filter_jit
    def advance(plant, flows):
        # the pipe wall as simulate has it (the same skip of far periods, so the same numbers)
        return pipe_substeps(consts, plant, PlantInput(flow_command=flows, current=current), dt, scenario.substeps,
                             wall, skip_far=True)

    range_lsb = float(np.float32(sensors.range_lsb))
    max_flow = np.float32(vehicle.pumps.max_flow)
    rec = {k: [] for k in ("eta", "nu", "meas", "cmd", "flows", "pump", "clear", "fix", "shadow_meas",
                           "shadow_flows", "force", "station", "ny", "nz")}
    rtt = []
    # compile both before arming: the first stream message must follow ARM within the failsafe timeout
    jax.block_until_ready(sense(sens, plant, jax.tree.map(lambda x: x[0], noise), ctrl, jnp.asarray(setpoints[0])))
    jax.block_until_ready(advance(plant, jnp.zeros(7, dtype))[0])
    with Qemu(elf, workdir) as q:
        link = Link(q.sock)
        link.wait(lambda m: isinstance(m, P.Status), timeout=20.0)  # booted
        link.send(P.Arm(seq=1, mode=MODE["onboard"]))
        link.wait(lambda m: isinstance(m, P.Status) and m.state == STATE["armed"], timeout=10.0)
        faults = duty_mismatches = 0
        for k in range(scenario.ticks):
            seq = (k + 1) & 0xFFFF
            sens, raw, ctrl, meas, shadow_flows, fix_valid, clear = sense(
                sens, plant, jax.tree.map(lambda x: x[k], noise), ctrl, jnp.asarray(setpoints[k]))
            t0 = time.monotonic()
            link.send(P.Setpoint(seq=seq, setpoint=tuple(float(v) for v in setpoints[k])))
            link.send(_sensors_frame(seq, raw, range_lsb))
            act = link.wait(lambda m: isinstance(m, P.Actuators), timeout=10.0)
            rtt.append(time.monotonic() - t0)
            if not act.armed:
                raise RuntimeError(f"tick {k}: the firmware is not armed (state {act.state})")
            # the flow whose duty the firmware sent: duty Q_max loses the flow's last bits on the way
            # back, which the loop can amplify (a sonar's millimetre flips) into a trajectory that
            # parts from simulate's; so where JAX's own flow gives the firmware's duty to the bit, the
            # plant gets that flow (the same duty, the same pump command), else duty Q_max (counted)
            duty = np.asarray(act.duty, np.float32)
            shadow = np.asarray(shadow_flows)
            same = (shadow.dtype == np.float32) & (np.clip(shadow / max_flow, np.float32(0), np.float32(1)) == duty)
            flows = np.where(same, shadow, duty * max_flow).astype(np.float32)
            duty_mismatches += int(np.sum(~same))
            faults = act.faults
            for name, v in (("eta", plant.eta), ("nu", plant.nu), ("meas", act.measurement),
                            ("cmd", ctrl.command), ("flows", flows), ("pump", plant.flows), ("clear", clear),
                            ("fix", fix_valid), ("shadow_meas", meas), ("shadow_flows", shadow_flows)):
                rec[name].append(np.asarray(v))
            plant, touch = advance(plant, jnp.asarray(flows))
            for name, v in (("force", touch.force), ("station", touch.station), ("ny", touch.ny), ("nz", touch.nz)):
                rec[name].append(np.asarray(v))
            if progress:
                progress(k + 1, scenario.ticks)
        stats = {"ticks": scenario.ticks, "rejected_by_host": link.decoder.rejected}
        if failsafe:
            stats["failsafe"] = _failsafe_check(link, sens, plant, noise, sense, setpoints, ctrl, range_lsb,
                                                scenario.ticks)
        link.send(P.GainsGet(seq=0))
        status = link.wait(lambda m: isinstance(m, P.Status), timeout=5.0)
        stats["firmware_rejected"] = status.rejected
        stats["firmware_accepted"] = status.accepted
    arr = {k: np.stack(v) for k, v in rec.items()}
    t = np.arange(scenario.ticks, dtype=np.float32) * np.float32(scenario.control_period)
    traj = Trajectory(t=t, eta=arr["eta"], nu=arr["nu"], setpoint=np.asarray(setpoints), measurement=arr["meas"],
                      command=arr["cmd"], flows=arr["flows"], pump_flows=arr["pump"], wall_clearance=arr["clear"],
                      contact_force=arr["force"], contact_station=arr["station"],
                      contact_angle=_contact_angles(arr["force"], arr["ny"], arr["nz"]),
                      fix_valid=arr["fix"], faults=np.asarray(faults))
    stats.update({
        "round_trip_ms_median": float(np.median(rtt) * 1e3), "round_trip_ms_p99": float(np.percentile(rtt, 99) * 1e3),
        "firmware_vs_jax_measurement_max_abs": float(np.max(np.abs(arr["meas"] - arr["shadow_meas"]))),
        "firmware_vs_jax_flow_max_abs_m3ps": float(np.max(np.abs(arr["flows"] - arr["shadow_flows"]))),
        "firmware_vs_jax_duty_mismatches": duty_mismatches,
        "image_size": sizes.strip().splitlines()[-1].split()[:3],
    })
    return traj, stats


def _failsafe_check(link, sens, plant, noise, sense, setpoints, ctrl, range_lsb, ticks):
    """Stop the SETPOINT stream with SENSORS still flowing; measure the trip on the firmware's clock."""
    import jax
    import jax.numpy as jnp

    n = noise.uniforms.shape[0]
    k_noise = jax.tree.map(lambda x: x[min(ticks, n) - 1], noise)
    # under the host's SENSORS the firmware sends a heartbeat as it accepts each SETPOINT: the last
    # armed one is stamped with the Due clock at the last accepted command
    beats = [m for _, m in link.log if isinstance(m, P.Heartbeat)]
    last_armed = max(m.uptime_ms for m in beats if m.state == STATE["armed"])
    seq = ticks + 100
    trip = None
    start = time.monotonic()
    while trip is None and time.monotonic() - start < 30.0:  # 300 ms of the guest's instruction clock
        seq += 1
        sens, raw, *_ = sense(sens, plant, k_noise, ctrl, jnp.asarray(setpoints[-1]))
        link.send(_sensors_frame(seq & 0xFFFF, raw, range_lsb))
        act = link.wait(lambda m: isinstance(m, P.Actuators), timeout=5.0)
        for _, m in link.log:
            if isinstance(m, P.Heartbeat) and m.state == STATE["failsafe"]:
                trip = m.uptime_ms
                break
        time.sleep(0.02)
    if trip is None:
        return {"tripped": False}
    # each check below first drops what was queued (a loaded host reads replies late: a reply to an
    # earlier frame must not stand for the answer to the next one)
    link.drain()
    seq += 1
    link.send(_sensors_frame(seq & 0xFFFF, raw, range_lsb))
    off_after = link.wait(lambda m: isinstance(m, P.Actuators), timeout=5.0)  # ACTUATORS after the trip
    # the stream comes back: still off (latched), so no armed ACTUATORS may follow
    link.drain()
    seq += 1
    link.send(P.Setpoint(seq=seq & 0xFFFF, setpoint=tuple(float(v) for v in setpoints[-1])))
    link.send(_sensors_frame(seq & 0xFFFF, raw, range_lsb))
    latched = link.wait(lambda m: isinstance(m, P.Actuators), timeout=5.0)
    link.send(_sensors_frame((seq + 1) & 0xFFFF, raw, range_lsb))  # a second period of the stream back
    latched_again = link.wait(lambda m: isinstance(m, P.Actuators), timeout=5.0)
    # ARM, then a fresh stream: on again
    link.drain()
    seq += 2
    link.send(P.Arm(seq=seq & 0xFFFF, mode=MODE["onboard"]))
    seq += 1
    link.send(P.Setpoint(seq=seq & 0xFFFF, setpoint=tuple(float(v) for v in setpoints[-1])))
    link.send(_sensors_frame(seq & 0xFFFF, raw, range_lsb))
    try:
        rearmed = link.wait(lambda m: isinstance(m, P.Actuators) and m.armed, timeout=5.0)
    except TimeoutError:
        rearmed = None
    return {"tripped": True, "latency_ms": int(trip - last_armed),
            "pumps_off_after_trip": (not off_after.armed) and max(off_after.duty) == 0.0,
            "latched_with_stream_back": all((not m.armed) and max(m.duty) == 0.0 for m in (latched, latched_again)),
            "rearmed_by_arm": rearmed is not None}


def cmd_pil(args):
    """CLI handler of ``jaxauv pil``."""
    from .. import io
    from ..cli import _Fail, _gains, _metrics

    missing = missing_tools()
    if missing:
        raise _Fail(f"pil needs {', '.join(missing)} (not found)")
    path = args.scenario or str(io.resources.files("jaxauv") / "data" / "table4_set1.toml")
    vehicle, scenario, seed = io.load_scenario_with_seed(path)
    gains = _gains(args.gains, float(np.asarray(scenario.control_period)))
    if args.duration is not None:
        ticks = int(round(args.duration / float(np.asarray(scenario.control_period))))
        if ticks < 1:
            raise io.ConfigError(f"--duration: {args.duration} s is shorter than one control period")
        scenario = dataclasses.replace(scenario, ticks=ticks)
    from .export_c import check_supported
    try:
        check_supported(scenario)
    except ValueError as exc:
        raise io.ConfigError(f"{path}: {exc}") from None
    with tempfile.TemporaryDirectory(prefix="jaxauv-pil-") as work:
        traj, stats = run_pil(vehicle, gains, scenario, seed, work, failsafe=args.failsafe)
    csv_text = io.trajectory_csv(traj)
    metrics = _metrics(traj)
    metrics_text = json.dumps(metrics, indent=2, allow_nan=False) + "\n"
    os.makedirs(args.out, exist_ok=True)
    io.atomic_write(os.path.join(args.out, "trajectory.csv"), csv_text)
    io.atomic_write(os.path.join(args.out, "metrics.json"), metrics_text)
    io.atomic_write(os.path.join(args.out, "pil.json"), json.dumps(stats, indent=2) + "\n")
    print(f"wrote {args.out}/trajectory.csv, metrics.json, pil.json "
          f"(firmware vs JAX measurement max {stats['firmware_vs_jax_measurement_max_abs']:.3g})")


def _contact_angles(force, ny, nz):
    """Where around the pipe each tick's contact was, as :func:`jaxauv.simulate.rollout` records it."""
    from ..wall import contact_angle

    hit = force > 0
    return np.where(hit, np.asarray(contact_angle(ny, np.where(hit, nz, -1.0))), 0.0)
