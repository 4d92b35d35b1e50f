"""The host loop: ``jaxauv hil --port URL [--mode tethered|onboard|paper-hil] --out DIR``.

A small state machine, every transition logged::

    disarmed --ARM sent--> arming --Due reports armed--> running --> done
                                                            \\--> failsafe (Due failsafe, link lost, SENSORS stale)

It runs at 10 Hz on monotonic deadlines (or, with ``lockstep``, once per
SENSORS frame of an emulated Due started with ``--lockstep``), all in one
thread: when the loop stalls nothing is sent, so the Due's watchdog sees the
stall (no heartbeat from a thread that does not know the loop's state).

Modes, per tick:

* ``tethered``: the latest SENSORS -> :func:`jaxauv.sensors.sensors_estimate`
  (the simulation's filters, triangulation and fusion, on the real readings)
  -> :func:`jaxauv.controller.controller_step` (jitted once) -> flows ->
  duties (flow / Q_max) -> COMMAND.  SENSORS older than two periods: a zero
  command and a logged fault.
* ``onboard``: the Due's own estimator and controller fly; the host sends the
  setpoint stream (SETPOINT) and logs SENSORS and ACTUATORS.
* ``paper-hil`` (the paper's own HIL): the Due's IMU attitude is the pitch
  and yaw setpoint; the host runs the plant, sensors and controller and shows
  the vehicle live.  The Due stays disarmed.

Output: ``DIR/trajectory.csv`` (the columns ``jaxauv simulate`` writes, then
raw sensor columns; flushed every tick, fsynced every second) and
``DIR/hil.json`` (loop statistics, frames, failsafe events, transitions).
In tethered and onboard mode the state columns are the host's estimates
(it cannot see the true state): y, z, pitch, yaw from the estimator, roll
and rates from the IMU, u from the speed reading, x its integral, v and w
the estimate's differences, the pump flows the pumps' first-order lag
applied to the commanded flows.
"""

from __future__ import annotations

import gc
import json
import math
import os
import signal
import sys
import threading
import time

import numpy as np

from .. import io
from . import messages as M
from . import protocol as P
from .link import Link, LinkLost
from .models import World

MODES = ("tethered", "onboard", "paper-hil")
STALE_PERIODS = 2
"""SENSORS older than this many periods: zero command, logged fault."""
BOOT_TIMEOUT_S = 5.0
SPIN_S = 0.005
"""The loop polls without sleeping for the last 5 ms before a deadline: a sleeping process on a busy
machine is woken milliseconds late, a running one is not (5 % of one core; with 2 ms a 2-minute soak
on a loaded 2-core machine had a tick jitter p99 of 2.4 ms)."""
"""How long to wait for the Due's first frame after opening (the programming port resets the board)."""

RAW_COLUMNS = (["imu_roll_deg", "imu_pitch_deg", "imu_yaw_deg", "imu_p_dps", "imu_q_dps", "imu_r_dps",
                "imu_ax_mps2", "imu_ay_mps2", "imu_az_mps2", "range_a_mm", "range_b_mm", "range_c_mm",
                "surge_raw_mps"] + [f"Qcmd{i}_lps" for i in range(1, 8)] + [f"duty{i}" for i in range(1, 8)]
               + ["sensors_age_ms", "due_time_ms", "fault"])


class _Row:
    """What :func:`jaxauv.io.trajectory_table` reads, for one tick."""

    def __init__(self, t, eta, nu, pump_flows, setpoint, measurement):
        self.t = np.asarray([t], np.float64)
        self.eta, self.nu = np.asarray(eta, np.float64)[None], np.asarray(nu, np.float64)[None]
        self.pump_flows = np.asarray(pump_flows, np.float64)[None]
        self.setpoint = np.asarray(setpoint, np.float64)[None]
        self.measurement = np.asarray(measurement, np.float64)[None]
        self.contact_force = np.zeros(1)  # not written: the host cannot know the wall's force (see CsvLog)


#: The simulate columns a HIL log has: all but wall_force_n, which only a simulation knows
#: (readers take a log without it as one with no wall contact information).
HIL_COLUMNS = [c for c in io.CSV_COLUMNS if c != "wall_force_n"]


class CsvLog:
    """trajectory.csv written a row at a time: flushed every row, fsynced every second.

    The fsync runs on a thread of its own: on a busy disk one fsync took
    hundreds of milliseconds, and in the loop's thread it delayed the next
    tick past the Due's link timeout.  A killed host loses nothing flushed;
    a lost machine at most the last second.
    """

    def __init__(self, path):
        self.fh = open(path, "w")
        self.fh.write(",".join(HIL_COLUMNS + RAW_COLUMNS) + "\n")
        self.fh.flush()
        self._done = threading.Event()
        self._syncer = threading.Thread(target=self._sync_every_second, name="csv-fsync", daemon=True)
        self._syncer.start()

    def _sync_every_second(self):
        fd = self.fh.fileno()
        while not self._done.wait(1.0):
            os.fsync(fd)  # of what the loop has flushed so far; the GIL is released meanwhile

    def write(self, row: _Row, raw):
        table = io.trajectory_table(row)[0][:len(HIL_COLUMNS) - 1]  # wall_force_n is the last column, left out
        values = np.concatenate([row.t, table, np.asarray(raw, np.float64)])  # t_s = k Ts in float64
        if not np.all(np.isfinite(values)):
            raise ValueError("non-finite value in a trajectory row; not written")
        self.fh.write(",".join(f"{x:.9g}" for x in values) + "\n")
        self.fh.flush()

    def close(self):
        self._done.set()
        self._syncer.join()
        self.fh.flush()
        os.fsync(self.fh.fileno())
        self.fh.close()


def _stats_ms(values):
    if not values:
        return {"median": None, "p99": None, "max": None, "n": 0}
    a = np.asarray(values, np.float64) * 1e3
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)), "max": float(np.max(a)),
            "n": int(a.size)}


class HostLoop:
    """One run against one Due.  ``run()`` returns the exit status; ``stats`` is hil.json's content."""

    def __init__(self, world: World, link: Link, *, mode="tethered", duration=None, out_dir=None,
                 lockstep=False, status=sys.stderr, port_name="", send_gains=False, stall=None, realtime=False):
        if mode not in MODES:
            raise io.ConfigError(f"--mode: {mode!r} is not one of {', '.join(MODES)}")
        self.world, self.link, self.mode, self.lockstep = world, link, mode, lockstep
        self.period = world.period
        duration = world.scenario.duration if duration is None else duration
        self.ticks = max(1, int(round(float(duration) / self.period)))
        self.out_dir, self.status_stream, self.port_name = out_dir, status, port_name
        self.send_gains = send_gains
        self.stall = stall  # (tick, seconds): test hook, the loop sleeps there as a stalled controller would
        self.realtime = realtime
        self.scheduling = "normal priority"
        self.state = "disarmed"
        self.transitions, self.faults, self.failsafe_events = [], [], []
        self.t0 = time.monotonic()
        self.sensors = None  # latest SENSORS and when it arrived
        self.sensors_at = -math.inf
        self.used_seq = None
        self.actuators = None
        self.device_status = None
        self.naks = []
        self.jitter, self.latency, self.reaction = [], [], []
        self.missed = 0
        self.stale_ticks = 0
        self.stop = False
        self.tty = bool(getattr(status, "isatty", lambda: False)())
        self._last_status_line = -math.inf

    # ------------------------------------------------------------ bookkeeping
    def _transition(self, to, why):
        now = time.monotonic()
        entry = {"t_s": round(now - self.t0, 6), "from": self.state, "to": to, "why": why}
        self.transitions.append(entry)
        print(f"\nhil: {self.state} -> {to} ({why})" if self.tty else f"hil: {self.state} -> {to} ({why})",
              file=self.status_stream, flush=True)
        self.state = to

    def _fault(self, tick, what):
        self.faults.append({"tick": tick, "t_s": round(time.monotonic() - self.t0, 6), "fault": what})

    def _ingest(self, msg):
        now = time.monotonic()
        if isinstance(msg, P.Sensors):
            if self.sensors is None or msg.seq != self.sensors.seq:
                self.sensors, self.sensors_at = msg, now
        elif isinstance(msg, P.Status):
            self.device_status = msg
            if msg.state == M.STATE["failsafe"] and self.state in ("running", "arming"):
                cause = {v: k for k, v in M.CAUSE.items()}.get(msg.cause, str(msg.cause))
                self.failsafe_events.append({"t_s": round(now - self.t0, 6), "source": "due", "cause": cause})
                self._transition("failsafe", f"the Due reports failsafe: {cause}")
        elif isinstance(msg, P.Heartbeat):
            if msg.state == M.STATE["failsafe"] and self.state == "running":
                self.link.send(P.GainsGet(seq=self.link.next_seq("GAINS_GET")))  # ask for STATUS and its cause
        elif isinstance(msg, P.Actuators):
            self.actuators = msg
        elif isinstance(msg, P.Nak):
            self.naks.append({"msg_id": msg.msg_id, "seq": msg.refused_seq, "reason": msg.reason})

    def _pump(self, timeout):
        for m in self.link.poll(timeout):
            self._ingest(m)

    def _status_line(self, tick, extra=""):
        now = time.monotonic()
        if not self.tty and now - self._last_status_line < 10.0:
            return
        self._last_status_line = now
        d = self.link.decoder
        quality = 100.0 * (1.0 - self.stale_ticks / max(1, tick + 1))
        text = (f"t {tick * self.period:7.1f} s | {self.mode} | {self.state} | armed "
                f"{'yes' if self.state == 'running' else 'no'} | link {quality:5.1f} % fresh, "
                f"{d.rejected} bad frames | overruns {self.missed}{extra}")
        if self.tty:
            print("\r" + text[:150], end="", file=self.status_stream, flush=True)
        else:
            print(text, file=self.status_stream, flush=True)

    # ------------------------------------------------------------ phases
    def _wait_boot(self):
        got = self.link.wait_for(lambda m: isinstance(m, (P.Status, P.Heartbeat, P.Sensors)), BOOT_TIMEOUT_S,
                                 sink=self._ingest)
        if got is None:
            d = self.link.decoder
            if d.foreign_version is not None:
                raise io.ConfigError(f"--port {self.port_name}: the firmware speaks protocol version "
                                     f"{d.foreign_version}, this host {M.PROTOCOL_VERSION}: flash matching firmware")
            raise RuntimeError(f"no answer from a Due on {self.port_name} within {BOOT_TIMEOUT_S} s "
                               f"({d.rejected} frames rejected)")
        self._ingest(got)

    def _upload_gains(self):
        msg = self.world.gains_message(seq=self.link.next_seq("GAINS_SET"))
        self.link.send(msg)
        ack = self.link.wait_for(lambda m: isinstance(m, (P.GainsAck, P.Nak)), 2.0, sink=self._ingest)
        if not isinstance(ack, P.GainsAck) or ack.crc != P.gains_crc(msg):
            raise RuntimeError(f"the Due did not take the gains ({ack!r})")

    def _arm(self):
        mode = "onboard" if self.mode == "onboard" else "tethered"
        for attempt in range(3):
            self._transition("arming", f"ARM ({mode}) sent" + (f", try {attempt + 1}" if attempt else ""))
            self.link.send(P.Arm(seq=self.link.next_seq("ARM"), mode=M.MODE[mode]))
            st = self.link.wait_for(lambda m: isinstance(m, P.Status) and m.state == M.STATE["armed"], 1.0,
                                    sink=self._ingest)
            if st is not None:
                self.device_status = st
                self._transition("running", "the Due reports armed")
                return True
        self._transition("failsafe", "the Due did not arm")
        return False

    # ------------------------------------------------------------ one tick per mode
    def _tick_tethered(self, tick, est_state, ctrl_state, aux):
        w = self.world
        now = time.monotonic()
        s = self.sensors
        age = now - self.sensors_at
        fault = 0
        # in lockstep the Due waits for the host: a reading is as fresh as its seq, whatever the clock says
        if s is None or (not self.lockstep and age > STALE_PERIODS * self.period):
            duty, fault = (0.0,) * M.N_PUMPS, 1
            self.stale_ticks += 1
            self._fault(tick, f"SENSORS {age * 1e3:.0f} ms old: zero command")
            meas, reading, flows = aux.get("meas"), None, np.zeros(7)
        elif self.used_seq is not None and s.seq == self.used_seq:
            # no new reading this period (late frame): hold the last command
            duty, flows, meas, reading = aux["duty"], aux["flows"], aux["meas"], None
        else:
            reading = w.reading_from_message(s)
            est_state, (meas, info) = w.estimate(est_state, reading)
            ctrl_state, flows = w.control(ctrl_state, w.setpoint(tick), meas, rate=info.rate)
            flows = np.asarray(flows, np.float64)
            duty = w.duty_from_flows(flows)
            self.used_seq = s.seq
        if self.stall is not None and tick == self.stall[0]:
            time.sleep(self.stall[1])
        self.link.send(P.Command(seq=self.link.next_seq("COMMAND"), armed=True, duty=duty))
        sent = time.monotonic()
        if reading is not None:
            self.reaction.append(sent - self.sensors_at)
        aux.update(duty=duty, flows=flows, meas=meas)
        return est_state, ctrl_state, duty, flows, meas, fault, sent

    # ------------------------------------------------------------ the run
    def run(self) -> int:
        csv = CsvLog(os.path.join(self.out_dir, "trajectory.csv")) if self.out_dir else None
        code = 0
        old = {sig: signal.signal(sig, self._on_signal) for sig in (signal.SIGTERM, signal.SIGINT)} \
            if _main_thread() else {}
        try:
            self._wait_boot()
            if self.mode == "onboard" and self.send_gains:
                self._upload_gains()
            gc.collect()
            gc.freeze()  # what is alive now is left alone by the collector: no long pause mid-run
            if self.realtime and not self.lockstep:  # (lockstep has no deadlines to keep)
                from .realtime import request
                self.scheduling = request()
                print(f"hil: {self.scheduling}", file=self.status_stream)
            # the phase of the Due's period: the arrival of a SENSORS frame read as it comes (frames queued
            # while the host was busy carry no timing)
            self._pump(0.0)
            last = None if self.sensors is None else self.sensors.seq
            got = self.link.wait_for(lambda m: isinstance(m, P.Sensors) and m.seq != last, 3 * self.period,
                                     sink=self._ingest)
            if got is not None:
                self._ingest(got)
            if self.mode != "paper-hil" and not self._arm():
                code = 1
            else:
                code = self._loop(csv)
        except LinkLost as exc:
            self.failsafe_events.append({"t_s": round(time.monotonic() - self.t0, 6), "source": "host",
                                         "cause": "link_lost"})
            self._transition("failsafe", str(exc))
            code = 1
        finally:
            gc.unfreeze()
            for sig, h in old.items():
                signal.signal(sig, h)
            if not self.link.closed:
                try:
                    self.link.send(P.Disarm(seq=self.link.next_seq("DISARM")))
                    self._pump(0.05)
                except LinkLost:
                    pass
            if csv is not None:
                csv.close()
            if self.out_dir:
                io.atomic_write(os.path.join(self.out_dir, "hil.json"),
                                json.dumps(self.stats(), indent=2, allow_nan=False) + "\n")
        return code

    def _on_signal(self, signum, frame):
        self.stop = True

    def _loop(self, csv) -> int:
        w = self.world
        est_state, ctrl_state = w.sensor_state0, w.controller_state0
        plant, sim_sens = w.plant0, w.sensor_state0  # paper-hil: the host's own vehicle
        aux = {"duty": (0.0,) * M.N_PUMPS, "flows": np.zeros(7), "meas": None}
        lag = 1.0 - math.exp(-self.period / float(np.asarray(w.vehicle.pumps.time_constant)))
        delivered = np.zeros(7)
        x_dead = float(np.asarray(w.scenario.eta0)[0])
        prev_meas = None
        hand_sp = None
        # ticks 10 ms after the Due's SENSORS arrive (both run 10 Hz; the phase is what matters): the next
        # such slot from now, so the first command follows the ARM within one period
        if not self.lockstep:
            now = time.monotonic()
            phase = self.sensors_at + 0.01 if math.isfinite(self.sensors_at) else now
            start = phase + max(0, math.ceil((now - phase) / self.period)) * self.period
        else:
            start = time.monotonic()
        self.run_start = start
        for tick in range(self.ticks):
            if self.stop:
                self._transition("done", "signal")
                break
            deadline = start + tick * self.period
            if self.lockstep:
                want = tick & 0xFFFF
                got = self.sensors is not None and self.sensors.seq == want
                if not got:
                    m = self.link.wait_for(lambda m: isinstance(m, P.Sensors) and m.seq == want, 2.0,
                                           sink=self._ingest)
                    if m is None:
                        self._transition("failsafe", f"no SENSORS for tick {tick} within 2 s")
                        return 1
                    self._ingest(m)
                t_start = time.monotonic()
            else:
                while True:  # sleep in select until just before the deadline, then spin to it
                    left = deadline - time.monotonic()
                    if left <= 0:
                        break
                    self._pump(left - SPIN_S if left > SPIN_S else 0.0)
                t_start = time.monotonic()
                self._pump(0.0)
                self.jitter.append(t_start - deadline)
            if self.state == "failsafe":
                break
            s = self.sensors
            if self.mode == "tethered":
                est_state, ctrl_state, duty, flows, meas, fault, sent = self._tick_tethered(
                    tick, est_state, ctrl_state, aux)
            elif self.mode == "onboard":
                self.link.send(P.Setpoint(seq=self.link.next_seq("SETPOINT"),
                                          setpoint=tuple(float(x) for x in w.setpoint(tick))))
                sent = time.monotonic()
                if self.lockstep:  # the Due answers this tick's setpoint with this tick's ACTUATORS
                    a = self.link.wait_for(lambda m: isinstance(m, P.Actuators) and m.seq == (tick & 0xFFFF), 2.0,
                                           sink=self._ingest)
                    if a is None:
                        self._transition("failsafe", f"no ACTUATORS for tick {tick} within 2 s")
                        return 1
                    self.actuators = a
                a = self.actuators
                duty = a.duty if a is not None else (0.0,) * M.N_PUMPS
                flows = np.asarray(duty) * w.max_flow
                meas = None if a is None else np.asarray(a.measurement)
                fault = int(s is None or time.monotonic() - self.sensors_at > STALE_PERIODS * self.period)
                self.stale_ticks += fault
            else:  # paper-hil
                if s is not None and time.monotonic() - self.sensors_at <= STALE_PERIODS * self.period:
                    hand_sp = (s.attitude_rad[1], s.attitude_rad[2])
                    fault = 0
                else:
                    fault = 1
                    self.stale_ticks += 1
                sp = np.array(w.setpoint(tick), np.float64)
                if hand_sp is not None:
                    sp[3], sp[4] = hand_sp
                eta_now, nu_now, pump_now = (np.asarray(plant.eta), np.asarray(plant.nu), np.asarray(plant.flows))
                sim_sens, (meas, info) = w.estimate(*w.measure(sim_sens, plant, tick))
                ctrl_state, flows = w.control(ctrl_state, sp, meas, rate=info.rate)
                flows = np.asarray(flows, np.float64)
                duty = w.duty_from_flows(flows)
                plant = w.plant_period(plant, np.asarray(flows, np.float32))
                self.link.send(P.Heartbeat(seq=self.link.next_seq("HEARTBEAT"),
                                           uptime_ms=int((time.monotonic() - self.t0) * 1000) & 0xFFFFFFFF,
                                           state=M.STATE["disarmed"]))
                sent = time.monotonic()
            self.latency.append(sent - t_start)
            if not self.lockstep and sent > deadline + self.period:
                self.missed += 1
            # ---- the log row
            t = tick * self.period
            sp_row = w.setpoint(tick)
            raw = self._raw_columns(s, flows, duty, fault)
            if self.mode == "paper-hil":
                row = _Row(t, eta_now, nu_now, pump_now, sp, np.zeros(5) if meas is None else np.asarray(meas, np.float64))
            else:
                m = np.zeros(5) if meas is None else np.asarray(meas, np.float64)
                att = np.zeros(3) if s is None else np.asarray(s.attitude_rad, np.float64)
                roll = att[0] + float(np.asarray(w.scenario.eta0)[3])
                vw = np.zeros(2) if prev_meas is None else (m[1:3] - prev_meas[1:3]) / self.period
                rates = np.zeros(3) if s is None else np.asarray(s.rates_radps, np.float64)
                eta = [x_dead, m[1], m[2], roll, m[3], m[4]]
                nu = [m[0], vw[0], vw[1], *rates]
                row = _Row(t, eta, nu, delivered, sp_row, m)
                x_dead += m[0] * self.period
                prev_meas = m
                delivered = delivered + lag * (np.asarray(flows, np.float64) - delivered)
            if csv is not None:
                csv.write(row, raw)
            pose = np.degrees(np.asarray(row.eta[0, 4:6]))
            target = np.degrees(np.asarray(row.setpoint[0, 3:5]))
            self._status_line(tick, f" | pitch {pose[0]:6.2f} ({target[0]:6.2f}) yaw {pose[1]:6.2f} "
                                    f"({target[1]:6.2f}) deg")
            if self.state == "failsafe":
                break
        else:
            self._transition("done", f"{self.ticks} periods")
        if self.tty:
            print(file=self.status_stream)
        return 1 if self.state == "failsafe" else 0

    def _raw_columns(self, s, flows, duty, fault):
        if s is None:
            imu = [0.0] * 9
            ranges = [-1.0] * 3
            surge, age, due_ms = 0.0, -1.0, 0.0
        else:
            imu = (list(np.degrees(s.attitude_rad)) + list(np.degrees(s.rates_radps)) + list(s.accel_mps2))
            ranges = [-1.0 if r == M.NO_ECHO else float(r) for r in s.range_mm]
            surge = s.surge_mps
            age = (time.monotonic() - self.sensors_at) * 1e3
            due_ms = float(s.due_time_ms)
        return (imu + ranges + [surge] + list(np.asarray(flows, np.float64) * 1e3) + list(duty)
                + [age, due_ms, float(fault)])

    def stats(self) -> dict:
        d = self.link.decoder
        st = self.device_status
        return {
            "mode": self.mode, "port": self.port_name, "lockstep": self.lockstep,
            "period_s": self.period, "periods": len(self.latency), "overruns": self.missed,
            "scheduling": self.scheduling,
            "missed_deadlines": self.missed,
            "tick_jitter_ms": _stats_ms(self.jitter),
            "controller_latency_ms": _stats_ms(self.latency),
            "sensors_to_command_ms": _stats_ms(self.reaction),
            "stale_sensor_ticks": self.stale_ticks,
            "frames": {"sent": self.link.sent, "accepted": d.accepted, "rejected": d.rejected,
                       "rejected_by": {k: v for k, v in d.reasons.items() if v}},
            "device": None if st is None else {
                "state": {v: k for k, v in M.STATE.items()}.get(st.state, st.state),
                "cause": {v: k for k, v in M.CAUSE.items()}.get(st.cause, st.cause),
                "accepted": st.accepted, "rejected": st.rejected, "overruns": st.overruns,
                "firmware_version": st.firmware_version, "protocol_version": st.protocol_version,
                "gains_crc": st.gains_crc},
            "failsafe_events": self.failsafe_events,
            "faults": self.faults[:1000],
            "naks": self.naks[:100],
            "transitions": self.transitions,
        }


def _main_thread():
    return threading.current_thread() is threading.main_thread()
