"""The emulated Due: the firmware's link and failsafe rules over a pty, with the simulator as its vehicle.

``jaxauv virtual-due [--scenario S.toml] [--seed N] [--lockstep]`` opens a
pty pair, prints ``port: <path>`` and serves one host at a time on that
path, as the firmware serves ``SerialUSB``.  Its vehicle is the simulator:
the plant (:func:`jaxauv.plant.plant_substeps`) and the measuring half of the
sensor chain (:func:`jaxauv.sensors.sensors_measure`), built from the
scenario exactly as ``jaxauv simulate`` builds them.

Rules (the firmware's, see hardware/PROTOCOL.md):

* boots disarmed; ARM arms, and the pumps run only once a fresh stream
  follows (COMMAND in tethered mode, SETPOINT in onboard mode);
* a stream frame whose seq is not newer than the last one is ignored;
* no fresh stream frame for 300 ms while armed: pumps off, failsafe,
  latched until the next ARM (the check runs at least every 5 ms and trips
  at 250 ms, so that even a late wake-up of this process on a busy machine
  has the pumps off within 300 ms of the last valid frame);
* the host closing the port (EIO on the master, a pulled cable) while
  armed: pumps off at once, failsafe ``link_lost``;
* opening the port resets the board: nothing is read or sent for
  ``--reset-delay-s`` (the programming port's auto-reset), then it boots;
  in this emulation every connection also restarts the scenario from its
  initial state, so each host run is reproducible;
* a host that opens the port at 1200 baud (read with ``termios.tcgetattr``
  on the master) is reported and refused; when it then closes the port the
  emulated flash (saved gains) is erased, as the Due's bootloader would.

``--lockstep``: the vehicle advances one control period per fresh stream
frame instead of on the clock, so a run is deterministic and equals
``simulate`` of the same scenario to float32 rounding.

stdout: ``port: <path>``, then one JSON object per control period
(``t_s, tick, state, armed, failsafe, cause, mode, duty, accepted, rejected,
eta, nu``) and one per event (``event``: connected, booted, armed, disarmed,
failsafe, disconnected, baud_1200, flash_erased; with ``mono_s``, the
system monotonic clock, comparable across processes).
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import select
import sys
import termios
import time
import tty

import numpy as np

from . import messages as M
from . import protocol as P
from .models import World

COMMAND_TIMEOUT_S = 0.3
"""The rule: pumps off, latched, no later than this after the last fresh stream frame while armed."""
TRIP_AFTER_S = 0.25
"""When the emulation trips: 50 ms early, the room a loaded host OS needs to deliver the frame and
wake this process (tripping at 295 ms, a test on a busy shared 2-core machine measured 300.4 ms);
the firmware, with its 1 ms loop, can trip at the full 300 ms.  Early is the safe side of the rule."""
CHECK_EVERY_S = 0.005
"""The loop wakes at least this often while armed."""
FIRMWARE_VERSION = 1


def _newer(seq: int, last: int | None) -> bool:
    """seq is newer than last on the 16-bit circle (half the circle ahead)."""
    return last is None or 0 < ((seq - last) & 0xFFFF) < 0x8000


class Firmware:
    """The emulated firmware's state machine, without I/O: ``handle(message, now)``, ``check(now)``.

    Replies and events are returned, not sent, so the rules can be tested
    alone and the process loop stays small.
    """

    def __init__(self, world: World, flash=None):
        self.world = world
        self.defaults = world.gains_message()
        self.flash = flash  # {"gains": GainsSet} or None; survives resets, not firmware uploads
        self.boot(0.0)

    def boot(self, now: float):
        self.state, self.cause, self.mode = "disarmed", "boot", "tethered"
        self.last_seq = None
        self.last_fresh = now
        self.stream = False
        self.duty = (0.0,) * M.N_PUMPS
        self.setpoint = None
        self.gains = self.flash["gains"] if self.flash else self.defaults
        self.controller = self.world.controller_from_message(self.gains)
        self.ctrl_state = None
        self.overruns = 0

    @property
    def armed(self) -> bool:
        return self.state == "armed"

    @property
    def pumps_on(self) -> bool:
        return self.armed and self.stream

    def _gains_ack(self):
        crc = P.gains_crc(self.gains)
        saved = bool(self.flash) and P.gains_crc(self.flash["gains"]) == crc
        fields = {f.name: getattr(self.gains, f.name) for f in M.BY_NAME["GAINS_SET"].fields}
        return P.GainsAck(**fields, crc=crc, saved=saved)

    def status(self, decoder: P.Decoder):
        return P.Status(state=M.STATE[self.state], cause=M.CAUSE[self.cause], mode=M.MODE[self.mode],
                        accepted=decoder.accepted & 0xFFFFFFFF, rejected=decoder.rejected & 0xFFFFFFFF,
                        overruns=self.overruns, firmware_version=FIRMWARE_VERSION,
                        protocol_version=M.PROTOCOL_VERSION, gains_crc=P.gains_crc(self.gains))

    def _nak(self, msg, reason):
        return P.Nak(msg_id=P.message_definition(msg).id, refused_seq=msg.seq, reason=M.NAK_REASON[reason])

    def _off(self, state, cause, now):
        self.state, self.cause = state, cause
        self.duty = (0.0,) * M.N_PUMPS
        self.stream = False
        return {"event": "failsafe" if state == "failsafe" else "disarmed", "cause": cause, "mono_s": now,
                "since_stream_s": now - self.last_fresh}

    def check(self, now: float):
        """The stream watchdog; returns an event when it trips."""
        if self.armed and now - self.last_fresh >= TRIP_AFTER_S:
            return self._off("failsafe", "command_timeout", now)
        return None

    def link_lost(self, now: float):
        if self.armed:
            return self._off("failsafe", "link_lost", now)
        return None

    def _validate_gains(self, msg) -> bool:
        nts = np.asarray(msg.N, np.float64) * msg.period_s
        supported = sum(M.GAIN_OPTIONS.values())
        return (abs(msg.period_s - self.world.period) < 1e-6 and bool(np.all((nts > 0) & (nts < 2)))
                and all(x >= 0 for x in msg.P + msg.I + msg.D) and 0 < msg.output_limit <= 1
                and (msg.options & ~supported) == 0
                # one encoding of "no filter": the time constants are zero without the option bit
                and (msg.options & M.GAIN_OPTIONS["command_filter"] or not any(msg.command_tau_s))
                # as the firmware: rates the estimator has (sway and heave: the Kalman velocity), with
                # derivative on measurement
                and (msg.rate_axes & ~self._rate_axes_allowed()) == 0
                and (not msg.rate_axes or msg.options & M.GAIN_OPTIONS["derivative_on_measurement"]))

    def _rate_axes_allowed(self) -> int:
        r = M.RATE_AXES
        return r["pitch"] | r["yaw"] | (r["sway"] | r["heave"] if self.world.sensors.estimator == "kalman" else 0)

    def handle(self, msg, now: float, decoder: P.Decoder):
        """(replies, events, stepped): stepped is True when a fresh stream frame arrived."""
        replies, events = [], []
        stepped = False
        if isinstance(msg, P.Arm):
            if msg.mode not in M.MODE.values():
                replies.append(self._nak(msg, "invalid_value"))
            else:
                if not self.armed:
                    self.state, self.cause = "armed", "none"
                    self.mode = {v: k for k, v in M.MODE.items()}[msg.mode]
                    self.last_seq, self.stream, self.last_fresh = None, False, now
                    self.ctrl_state = None
                    events.append({"event": "armed", "mode": self.mode, "mono_s": now})
                replies.append(self.status(decoder))
        elif isinstance(msg, P.Disarm):
            if self.state != "disarmed":
                events.append(self._off("disarmed", "disarm", now))
            replies.append(self.status(decoder))
        elif isinstance(msg, (P.Command, P.Setpoint)):
            wanted = P.Command if self.mode == "tethered" else P.Setpoint
            if not self.armed or not isinstance(msg, wanted):
                replies.append(self._nak(msg, "wrong_state"))
            elif _newer(msg.seq, self.last_seq):  # stale or repeated frames are ignored
                self.last_seq, self.last_fresh, self.stream = msg.seq, now, True
                if isinstance(msg, P.Command):
                    self.duty = msg.duty if msg.armed else (0.0,) * M.N_PUMPS
                else:
                    self.setpoint = msg.setpoint
                stepped = True
        elif isinstance(msg, P.GainsSet):
            if self.armed:
                replies.append(self._nak(msg, "wrong_state"))
            elif not self._validate_gains(msg):
                replies.append(self._nak(msg, "invalid_value"))
            else:
                self.gains = P.GainsSet(**{f.name: getattr(msg, f.name)
                                           for f in M.BY_NAME["GAINS_SET"].fields})
                self.controller = self.world.controller_from_message(self.gains)
                self.world.warm_controller(self.controller)  # disarmed: no deadline is running yet
                replies.append(self._gains_ack())
        elif isinstance(msg, P.GainsGet):
            replies += [self._gains_ack(), self.status(decoder)]
        elif isinstance(msg, P.GainsSave):
            if msg.crc != P.gains_crc(self.gains):
                replies.append(self._nak(msg, "crc_mismatch"))
            else:
                self.flash = {"gains": self.gains}
                replies.append(self._gains_ack())
        elif isinstance(msg, P.Heartbeat):
            pass
        else:
            replies.append(self._nak(msg, "unsupported"))
        return replies, events, stepped


class VirtualDue:
    """The process: a pty, the firmware rules, the vehicle, and the JSON log on stdout."""

    def __init__(self, world: World, *, lockstep=False, reset_delay=0.2, out=sys.stdout):
        self.world, self.lockstep, self.reset_delay, self.out = world, lockstep, reset_delay, out
        self.firmware = Firmware(world)
        self.period = world.period

    # ------------------------------------------------------------ output
    def emit(self, obj):
        self.out.write(json.dumps(obj, allow_nan=False) + "\n")
        self.out.flush()

    def _write(self, msg):
        if self.trapped or not self.connected:
            return
        try:
            os.write(self.master, P.encode(msg))
        except BlockingIOError:  # the host is not reading: drop, as a full USB buffer would
            self.dropped += 1
        except OSError as exc:
            if exc.errno != errno.EIO:
                raise
            self._disconnect(time.monotonic())

    # ------------------------------------------------------------ the vehicle
    def _restart_world(self):
        w = self.world
        self.plant, self.sens, self.est = w.plant0, w.sensor_state0, w.sensor_state0
        self.tick = 0
        self.last_sensors = None

    def _measure(self, now):
        """Measure the vehicle at the current tick and send SENSORS (and ACTUATORS)."""
        fw, w = self.firmware, self.world
        self.sens, self.reading = w.measure(self.sens, self.plant, self.tick)
        self.estimated = None
        flags = (M.SENSOR_FLAGS["armed"] if fw.armed else 0) | (M.SENSOR_FLAGS["failsafe"]
                                                                 if fw.state == "failsafe" else 0)
        time_ms = int(round(self.tick * self.period * 1000)) if self.lockstep else int((now - self.boot_at) * 1000)
        self.last_sensors = w.sensors_message(self.reading, seq=self.tick, time_ms=time_ms, flags=flags)
        self._write(self.last_sensors)
        if fw.mode != "onboard":
            self._actuators()
        elif not self.lockstep and fw.armed:
            self._onboard_control()
            self._actuators()
        self._period_line()

    def _actuators(self):
        """ACTUATORS for this tick: the duties in force and, onboard, the estimate they came from."""
        fw = self.firmware
        meas = (0.0,) * M.N_AXES if self.estimated is None else self.estimated
        self._write(P.Actuators(seq=self.tick & 0xFFFF, armed=fw.pumps_on, state=M.STATE[fw.state],
                                duty=fw.duty if fw.pumps_on else (0.0,) * M.N_PUMPS, measurement=meas, faults=0))

    def _onboard_control(self):
        """The firmware's own estimator on this tick's reading (once), then its controller when the pumps run."""
        fw, w = self.firmware, self.world
        if self.estimated is None:
            self.est, (meas, info) = w.estimate(self.est, self.reading)
            self.meas, self.rate = meas, info.rate
            m = np.asarray(meas, np.float32)
            self.estimated = tuple(float(x) for x in m) if np.all(np.isfinite(m)) else (0.0,) * M.N_AXES
        if fw.pumps_on and fw.setpoint is not None:
            if fw.ctrl_state is None:
                fw.ctrl_state = w.controller_state_for(fw.controller)
            fw.ctrl_state, flows = w.control(fw.ctrl_state, fw.setpoint, self.meas, fw.controller, self.rate)
            fw.duty = w.duty_from_flows(flows)

    def _advance(self):
        """One control period of the vehicle with the pumps as the firmware drives them now."""
        fw = self.firmware
        duty = fw.duty if fw.pumps_on else (0.0,) * M.N_PUMPS
        self.plant = self.world.plant_period(self.plant, self.world.flows_from_duty(duty))
        self.tick += 1

    def _period_line(self):
        fw = self.firmware
        self.emit({"t_s": round(self.tick * self.period, 6), "tick": self.tick, "state": fw.state,
                   "armed": fw.armed, "failsafe": fw.state == "failsafe", "cause": fw.cause, "mode": fw.mode,
                   "duty": [float(x) for x in (fw.duty if fw.pumps_on else (0.0,) * M.N_PUMPS)],
                   "accepted": self.decoder.accepted, "rejected": self.decoder.rejected,
                   "eta": [float(x) for x in np.asarray(self.plant.eta, np.float64)],
                   "nu": [float(x) for x in np.asarray(self.plant.nu, np.float64)]})

    # ------------------------------------------------------------ connection
    def _connect(self, now):
        self.connected = True
        self.trapped = False
        self.booted = False
        self.boot_at = now + self.reset_delay
        self.decoder = P.Decoder()
        termios.tcflush(self.master, termios.TCIOFLUSH)
        self.emit({"event": "connected", "mono_s": now})

    def _boot(self, now):
        self.booted = True
        self.firmware.boot(now)
        self._restart_world()
        self.next_tick = now + self.period
        self.next_status = now
        self.emit({"event": "booted", "mono_s": now, "lockstep": self.lockstep})
        self._write(self.firmware.status(self.decoder))
        self._measure(now)

    def _disconnect(self, now):
        if not self.connected:
            return
        self.connected = False
        ev = self.firmware.link_lost(now) if self.booted else None
        if ev is not None:
            self.emit(ev)
        if self.trapped:
            self.firmware.flash = None
            self.emit({"event": "flash_erased", "mono_s": now,
                       "why": "closed after a 1200-baud open: a Due's bootloader erases the flash"})
        self.emit({"event": "disconnected", "mono_s": now})

    def _baud_1200(self) -> bool:
        attrs = termios.tcgetattr(self.master)
        return termios.B1200 in (attrs[4], attrs[5])

    # ------------------------------------------------------------ the loop
    def serve(self, *, max_seconds=None):
        self.master, slave = os.openpty()
        tty.setraw(slave)
        path = os.ttyname(slave)
        os.close(slave)  # only the host holds the slave open: its close gives EIO here
        fcntl.fcntl(self.master, fcntl.F_SETFL, fcntl.fcntl(self.master, fcntl.F_GETFL) | os.O_NONBLOCK)
        self.connected = self.trapped = self.booted = False
        self.dropped = 0
        self.decoder = P.Decoder()
        self._restart_world()
        self.out.write(f"port: {path}\n")
        self.out.flush()
        end = None if max_seconds is None else time.monotonic() + max_seconds
        while end is None or time.monotonic() < end:
            now = time.monotonic()
            if not self.connected:
                try:
                    os.read(self.master, 4096)
                except BlockingIOError:  # a host has the slave open
                    self._connect(now)
                    continue
                except OSError as exc:
                    if exc.errno != errno.EIO:
                        raise
                time.sleep(0.01)
                continue
            self._serve_once(now)

    def _serve_once(self, now):
        fw = self.firmware
        if not self.trapped and self._baud_1200():
            self.trapped = True
            if self.booted:
                ev = fw.link_lost(now)
                if ev is not None:
                    self.emit(ev)
            self.emit({"event": "baud_1200", "mono_s": now,
                       "why": "host opened the port at 1200 baud (the Due's erase trigger): refusing to talk"})
            print("virtual-due: the host opened the port at 1200 baud; a real Due would erase its flash when "
                  "the port closes. Refusing to talk.", file=sys.stderr, flush=True)
        # when to wake next: the next period, the watchdog, the status, the end of the reset
        wake = [now + 0.05]
        if not self.booted:
            wake.append(self.boot_at)
        else:
            if not self.lockstep:
                wake.append(self.next_tick)
            if fw.armed:
                wake.append(now + CHECK_EVERY_S)
            wake.append(self.next_status)
        timeout = max(0.0, min(wake) - now)
        try:
            ready, _, _ = select.select([self.master], [], [], timeout)
            data = os.read(self.master, 4096) if ready else b""
        except BlockingIOError:
            data = b""
        except OSError as exc:
            if exc.errno != errno.EIO:
                raise
            self._disconnect(time.monotonic())
            return
        now = time.monotonic()
        if not self.booted:
            if now >= self.boot_at and not self.trapped:
                self._boot(now)
            return  # the board is resetting: input is lost
        if self.trapped:
            return
        for msg in self.decoder.feed(data):
            replies, events, stepped = fw.handle(msg, now, self.decoder)
            for ev in events:
                self.emit(ev)
            for r in replies:
                self._write(r)
            if stepped and self.lockstep:
                if fw.mode == "onboard":
                    self._onboard_control()
                    self._actuators()
                self._advance()
                self._measure(now)
        ev = fw.check(now)
        if ev is not None:
            self.emit(ev)
        if now >= self.next_status:
            self._write(P.Heartbeat(uptime_ms=int((now - self.boot_at) * 1000) & 0xFFFFFFFF,
                                    state=M.STATE[fw.state]))
            self._write(fw.status(self.decoder))
            if self.lockstep and self.last_sensors is not None:
                self._write(self.last_sensors)  # the host may have missed it
            self.next_status = now + (0.1 if self.lockstep else 1.0)
        if not self.lockstep and now >= self.next_tick:
            if now - self.next_tick > self.period:  # whole periods missed (the host machine stalled)
                missed = int((now - self.next_tick) / self.period)
                fw.overruns += missed
                self.next_tick += missed * self.period
            self.next_tick += self.period
            self._advance()
            self._measure(now)
            self._write(P.Heartbeat(uptime_ms=int((now - self.boot_at) * 1000) & 0xFFFFFFFF,
                                    state=M.STATE[fw.state]))


def run(args) -> int:
    """``jaxauv virtual-due``: load the scenario, compile, serve until killed."""
    from .. import io
    from ..cli import _builtin_scenario_path, _gains

    path = args.scenario or _builtin_scenario_path()
    vehicle, scenario, seed = io.load_scenario_with_seed(path)
    seed = seed if args.seed is None else args.seed
    gains = _gains(args.gains, float(np.asarray(scenario.control_period)))
    world = World(vehicle, gains, scenario, seed, where=str(path))
    world.warm_up()
    if getattr(args, "realtime", False) and not args.lockstep:
        from .realtime import request
        print(f"virtual-due: {request()}", file=sys.stderr)
    due = VirtualDue(world, lockstep=args.lockstep, reset_delay=args.reset_delay_s)
    try:
        due.serve(max_seconds=args.max_seconds)
    except KeyboardInterrupt:
        pass
    return 0
