"""The host loop and the failsafes against the emulated Due running in real time on a pty."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

serial = pytest.importorskip("serial", reason="pyserial is not installed")

import hil_support as H  # noqa: E402
from jaxauv import io  # noqa: E402
from jaxauv.hil import messages as M, protocol as P  # noqa: E402
from jaxauv.hil.host import HostLoop  # noqa: E402
from jaxauv.hil.link import Link, open_port  # noqa: E402
from jaxauv.hil.virtual_due import COMMAND_TIMEOUT_S, TRIP_AFTER_S  # noqa: E402


@pytest.fixture(scope="module")
def scenario(tmp_path_factory):
    return H.write_scenario(tmp_path_factory.mktemp("hil-loop"))


@pytest.fixture(scope="module")
def due(scenario, tmp_path_factory):
    with H.running_due(scenario, tmp_path_factory.getbasetemp()) as proc:
        yield proc


@pytest.fixture(scope="module")
def world(scenario, due):
    # compiled here while the device compiles in its own process
    return H.world(scenario)


def _connect(due):
    due.drain()
    c = H.Client(due.port)
    due.event("booted", 10)
    c.wait(P.Status, 5)
    return c


def _close(due, c):
    """Close, and wait until the Due has seen it (a reopen before that would look like no unplug at all)."""
    c.close()
    due.event("disconnected", 5)


def _arm_and_stream(due, c, seconds=0.6):
    c.link.send(P.Arm(seq=1, mode=M.MODE["tethered"]))
    c.wait(P.Status, 2, lambda m: m.state == M.STATE["armed"])
    last = None
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        last = c.command(0.5)
        c.link.poll(0.1)
    line = due.wait(lambda o: "tick" in o and o["armed"] and o["duty"][0] > 0, 2)
    assert line["duty"] == pytest.approx([0.5] * 7)
    return last


def test_host_loop_tethered_real_time(due, world, scenario, tmp_path):
    due.drain()
    link = Link(open_port(due.port))
    try:
        loop = HostLoop(world, link, mode="tethered", duration=2.0, out_dir=str(tmp_path), port_name=due.port)
        code = loop.run()
    finally:
        link.close()
    assert code == 0, loop.transitions
    assert [t["to"] for t in loop.transitions] == ["arming", "running", "done"]
    stats = json.loads((tmp_path / "hil.json").read_text())
    assert stats["periods"] == 20 and stats["frames"]["rejected"] == 0 and stats["failsafe_events"] == []
    assert stats["stale_sensor_ticks"] == 0
    assert stats["device"]["protocol_version"] == M.PROTOCOL_VERSION
    print(f"\nhost loop 2 s: missed {stats['missed_deadlines']}, jitter p99 {stats['tick_jitter_ms']['p99']:.2f} ms, "
          f"latency p99 {stats['controller_latency_ms']['p99']:.2f} ms")
    # the file identify reads: simulate's columns, then the raw readings
    log = io.read_trajectory_csv(tmp_path / "trajectory.csv")
    hil_columns = [c for c in io.CSV_COLUMNS if c != "wall_force_n"]  # only a simulation knows the wall's force
    assert len(log["t_s"]) == 20 and list(log)[:len(hil_columns)] == hil_columns
    assert np.allclose(np.diff(log["t_s"]), 0.1)
    # the Due drove the pumps with what the host sent: the duties in its log are the host's
    duties = np.stack([log[f"duty{i}"] for i in range(1, 8)], 1)
    assert np.all((duties >= 0) & (duties <= 1)) and duties.max() > 0.1
    assert np.allclose(np.stack([log[f"Qcmd{i}_lps"] for i in range(1, 8)], 1),
                       duties * world.max_flow * 1e3, atol=1e-6)
    # the raw pitch reading plus the declared start is what the estimator filtered
    assert np.all(np.abs(log["imu_pitch_deg"] - log["pitch_deg"]) < 1.0)
    ranges = np.stack([log[c] for c in ("range_a_mm", "range_b_mm", "range_c_mm")], 1)
    assert np.all((ranges == -1) | ((ranges > 100) & (ranges <= 2000)))
    assert due.wait(lambda o: o.get("event") == "disconnected", 5)


def test_failsafe_stream_stopped_latched(due):
    c = _connect(due)
    try:
        last = _arm_and_stream(due, c)
        ev = due.event("failsafe", 2)
        latency = ev["mono_s"] - last
        print(f"\nstream stopped -> pumps off: {latency * 1e3:.1f} ms after the last valid COMMAND")
        assert ev["cause"] == "command_timeout"
        assert TRIP_AFTER_S <= latency <= COMMAND_TIMEOUT_S  # never early, never late
        # latched: a fresh command stream alone does not restart the pumps
        for _ in range(5):
            c.command(0.7)
            c.link.poll(0.05)
        line = due.wait(lambda o: "tick" in o, 2)
        line = due.wait(lambda o: "tick" in o, 2)
        assert line["failsafe"] and line["duty"] == [0.0] * 7
        st = c.wait(P.Status, 3, lambda m: m.state == M.STATE["failsafe"])
        assert st.cause == M.CAUSE["command_timeout"]
        # ARM, then a fresh stream, re-enables
        c.link.send(P.Arm(seq=2, mode=M.MODE["tethered"]))
        c.wait(P.Status, 2, lambda m: m.state == M.STATE["armed"])
        for _ in range(4):
            c.command(0.25)
            c.link.poll(0.1)
        line = due.wait(lambda o: "tick" in o and o["duty"][0] > 0, 2)
        assert line["duty"] == pytest.approx([0.25] * 7) and not line["failsafe"]
    finally:
        _close(due, c)


def test_repeated_seq_does_not_feed_the_watchdog(due):
    c = _connect(due)
    start = len(due.log)
    try:
        c.link.send(P.Arm(seq=1, mode=M.MODE["tethered"]))
        c.wait(P.Status, 2, lambda m: m.state == M.STATE["armed"])
        first = c.command(0.5, seq=100)
        # the same seq again and older ones, every 50 ms: all ignored
        for i in range(12):
            c.command(0.9, seq=100 if i % 2 else 40)
            c.link.poll(0.05)
        ev = due.event("failsafe", 2)
        assert ev["cause"] == "command_timeout"
        assert ev["mono_s"] - first <= COMMAND_TIMEOUT_S
        ticks = [o for o in due.log[start:] if "tick" in o and o["armed"]]
        assert all(d in (0.0, 0.5) for o in ticks for d in o["duty"])  # 0.9 was never applied
    finally:
        _close(due, c)


def test_failsafe_cable_pulled(due):
    c = _connect(due)
    _arm_and_stream(due, c, 0.4)
    closed = time.monotonic()
    c.close()
    ev = due.event("failsafe", 2)
    latency = ev["mono_s"] - closed
    print(f"\ncable pulled -> pumps off: {latency * 1e3:.1f} ms after the port closed")
    assert ev["cause"] == "link_lost" and latency <= COMMAND_TIMEOUT_S
    due.event("disconnected", 5)


def test_failsafe_host_killed(due, scenario, tmp_path, tmp_path_factory):
    due.drain()
    host = subprocess.Popen([sys.executable, "-m", "jaxauv.cli", "hil", "--port", due.port, "--scenario", scenario,
                             "--duration", "60", "--out", str(tmp_path)], env=H.env(tmp_path_factory.getbasetemp()),
                            cwd=H.ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        due.wait(lambda o: "tick" in o and o["armed"] and max(o["duty"]) > 0, 240)
        due.wait(lambda o: "tick" in o, 2)
        host.send_signal(signal.SIGKILL)
        killed = time.monotonic()
        ev = due.event("failsafe", 2)
    finally:
        if host.poll() is None:
            host.kill()
        host.wait(10)
    due.event("disconnected", 5)
    latency = ev["mono_s"] - killed
    print(f"\nhost killed (-9) -> pumps off: {latency * 1e3:.1f} ms")
    assert latency <= COMMAND_TIMEOUT_S
    # the killed run's log is whole up to its last period (flushed every tick)
    log = io.read_trajectory_csv(tmp_path / "trajectory.csv")
    assert len(log["t_s"]) >= 1


def test_host_stall_trips_the_watchdog(due, world):
    """The loop sends nothing while its controller stalls, so the Due times out (no heartbeat thread)."""
    due.drain()
    link = Link(open_port(due.port))
    try:
        loop = HostLoop(world, link, mode="tethered", duration=3.0, port_name=due.port, stall=(5, 0.6))
        code = loop.run()
    finally:
        link.close()
    ev = due.wait(lambda o: o.get("event") == "failsafe", 5)
    due.event("disconnected", 5)
    assert ev["cause"] == "command_timeout" and ev["since_stream_s"] <= COMMAND_TIMEOUT_S
    assert code == 1 and loop.state == "failsafe"
    assert any("failsafe" in t["why"] for t in loop.transitions)


def test_paper_hil_takes_the_imu_attitude_as_setpoint(due, world, tmp_path):
    due.drain()
    link = Link(open_port(due.port))
    try:
        loop = HostLoop(world, link, mode="paper-hil", duration=1.0, out_dir=str(tmp_path), port_name=due.port)
        assert loop.run() == 0
    finally:
        link.close()
    due.event("disconnected", 5)
    log = io.read_trajectory_csv(tmp_path / "trajectory.csv")
    fresh = log["fault"] == 0
    assert fresh.sum() >= 8
    assert np.allclose(log["pitch_sp_deg"][fresh], log["imu_pitch_deg"][fresh], atol=1e-5)
    assert np.allclose(log["yaw_sp_deg"][fresh], log["imu_yaw_deg"][fresh], atol=1e-5)
    # the Due stayed disarmed; the host's own vehicle moved
    assert not any(o["armed"] for o in due.log[-8:] if "tick" in o)
    assert np.ptp(log["Q1_lps"]) > 0


def test_refuses_1200_baud(due, tmp_path):
    from jaxauv.cli import main

    assert main(["hil", "--port", due.port, "--baud", "1200", "--out", str(tmp_path / "o")]) == 2
    assert not (tmp_path / "o").exists()  # refused before anything was loaded or opened


def _gains_ack(due):
    c = _connect(due)
    try:
        c.link.send(P.GainsGet(seq=1))
        return c.wait(P.GainsAck, 2)
    finally:
        _close(due, c)


def test_deploy_reads_back_and_saves_only_when_asked(due, world, scenario, tmp_path, capsys):
    from jaxauv.cli import main
    from jaxauv.hil.models import gains_message

    doc = world.gains.to_dict()
    doc["pitch"]["P"] = 12.5
    path = tmp_path / "g.json"
    path.write_text(json.dumps(doc))
    want = P.gains_crc(gains_message(io.load_gains(path), world.scenario))
    defaults = P.gains_crc(world.gains_message())
    assert want != defaults
    due.drain()
    assert main(["deploy", str(path), "--port", due.port, "--scenario", scenario]) == 0
    out = capsys.readouterr().out
    assert f"0x{want:04X} read back and matching" in out and "not saved" in out
    due.event("disconnected", 5)
    # opening the port resets the board: unsaved gains are gone, the compiled-in ones are back
    ack = _gains_ack(due)
    assert ack.crc == defaults and not ack.saved
    assert main(["deploy", str(path), "--port", due.port, "--scenario", scenario, "--save"]) == 0
    assert "a firmware upload erases saved gains" in capsys.readouterr().out
    due.event("disconnected", 5)
    ack = _gains_ack(due)
    assert ack.crc == want and ack.saved and ack.P[3] == 12.5


def test_1200_baud_trap_on_the_due_side(due, world):
    """A 1200-baud open is reported and refused; closing it erases the emulated flash (saved gains)."""
    from jaxauv.hil.deploy import deploy

    due.drain()
    c = H.Client(due.port)
    try:
        due.event("booted", 10)
        c.wait(P.Status, 5)
        c.link.send(P.GainsGet(seq=1))
        defaults = c.wait(P.GainsAck, 2)
        changed = P.GainsSet(**{f.name: getattr(defaults, f.name) for f in M.BY_NAME["GAINS_SET"].fields})
        changed = dataclasses.replace(changed, P=(1.0, 2.0, 3.0, 4.0, 5.0))
        saved = deploy(c.link, changed, save=True, out=open(os.devnull, "w"))
        assert saved.saved
    finally:
        _close(due, c)
    trap = serial.Serial(due.port, 1200, timeout=0)  # pyserial itself: our open_port would refuse
    try:
        ev = due.event("baud_1200", 5)
        assert "1200" in ev["why"]
        time.sleep(0.4)
        trap.write(P.encode(P.GainsGet(seq=2)))
        time.sleep(0.3)
        assert trap.read(4096) == b""  # refused: no frame comes back
    finally:
        trap.close()
    due.event("flash_erased", 5)
    c = H.Client(due.port)
    try:
        due.event("booted", 10)
        c.wait(P.Status, 5)
        c.link.send(P.GainsGet(seq=3))
        after = c.wait(P.GainsAck, 2)
        assert not after.saved and after.crc == P.gains_crc(world.gains_message()) != saved.crc
    finally:
        _close(due, c)


def test_stale_sensors_give_a_zero_command_and_a_fault(world):
    """SENSORS older than two periods: the host sends zero duties (not its last command) and logs it."""
    link = Link(serial.serial_for_url("loop://", timeout=0))
    loop = HostLoop(world, link, mode="tethered", duration=1.0)
    state, reading = world.measure(world.sensor_state0, world.plant0, 0)
    loop.sensors = world.sensors_message(reading, seq=1, time_ms=0, flags=0)
    aux = {"duty": (0.7,) * 7, "flows": np.zeros(7), "meas": None}
    loop.sensors_at = time.monotonic() - 0.05  # fresh: the estimator and controller run
    _, _, duty, *_ = loop._tick_tethered(0, world.sensor_state0, world.controller_state0, aux)
    assert max(duty) > 0 and loop.faults == []
    loop.sensors_at = time.monotonic() - 0.25  # 2.5 periods old
    _, _, duty, _, _, fault, _ = loop._tick_tethered(1, world.sensor_state0, world.controller_state0, aux)
    assert duty == (0.0,) * 7 and fault == 1 and "old: zero command" in loop.faults[-1]["fault"]
    sent = P.Decoder().feed(link.port.read(4096))
    assert len(sent) == 2 and max(sent[0].duty) > 0 and sent[1].duty == (0.0,) * 7
    link.close()


def test_firmware_rules_without_io(world):
    """The emulated firmware's state machine alone: gains refused while armed or out of range, and the
    watchdog running from the ARM even before any command arrives."""
    from jaxauv.hil.virtual_due import Firmware

    fw, d = Firmware(world), P.Decoder()
    assert fw.state == "disarmed" and fw.cause == "boot"
    good = world.gains_message()
    (nak,), _, _ = fw.handle(dataclasses.replace(good, N=(30.0,) * 5), 0.0, d)  # N Ts = 3
    assert isinstance(nak, P.Nak) and nak.reason == M.NAK_REASON["invalid_value"]
    (ack,), _, _ = fw.handle(dataclasses.replace(good, P=(1.0,) * 5), 0.0, d)
    assert isinstance(ack, P.GainsAck) and ack.P == (1.0,) * 5 and not ack.saved
    fw.handle(P.Arm(seq=1, mode=M.MODE["tethered"]), 1.0, d)
    (nak,), _, _ = fw.handle(good, 1.01, d)
    assert nak.reason == M.NAK_REASON["wrong_state"]
    assert fw.check(1.0 + TRIP_AFTER_S - 0.001) is None and not fw.pumps_on
    ev = fw.check(1.0 + TRIP_AFTER_S)
    assert ev["cause"] == "command_timeout" and fw.state == "failsafe"
    # latched: a fresh command now is refused
    (nak,), _, stepped = fw.handle(P.Command(seq=5, armed=True, duty=(0.5,) * 7), 1.5, d)
    assert nak.reason == M.NAK_REASON["wrong_state"] and not stepped and fw.duty == (0.0,) * 7


def test_firmware_command_filter_without_io(world):
    """The emulated firmware takes the command low-pass from GAINS_SET: time constants without the option
    bit are refused, with it the controller it runs is the scenario's controller with that filter, step for
    step to the bit, and clearing the bit brings back the unfiltered controller."""
    import jax.numpy as jnp

    from jaxauv.hil.virtual_due import Firmware

    fw, d = Firmware(world), P.Decoder()
    bit = M.GAIN_OPTIONS["command_filter"]
    good = world.gains_message()
    plain = dataclasses.replace(good, options=good.options & ~bit, command_tau_s=(0.0,) * 5)
    tau = (0.1, 0.25, 0.4, 0.15, 0.3)
    (nak,), _, _ = fw.handle(dataclasses.replace(plain, command_tau_s=tau), 0.0, d)
    assert isinstance(nak, P.Nak) and nak.reason == M.NAK_REASON["invalid_value"]
    (ack,), _, _ = fw.handle(dataclasses.replace(plain, options=plain.options | bit, command_tau_s=tau), 0.0, d)
    assert isinstance(ack, P.GainsAck) and ack.command_tau_s == tuple(float(np.float32(t)) for t in tau)
    want = dataclasses.replace(world.controller, command_tau=jnp.asarray(tau, world.dtype))
    assert np.array_equal(fw.controller.command_tau, want.command_tau)
    s_fw = s_want = s_raw = world.controller_state0
    sp = jnp.asarray([0.1, 0.05, -0.05, 0.1, -0.2], world.dtype)
    meas = jnp.zeros(5, world.dtype)
    for _ in range(5):
        s_fw, f_fw = world.control(s_fw, sp, meas, fw.controller)
        s_want, f_want = world.control(s_want, sp, meas, want)
        s_raw, f_raw = world.control(s_raw, sp, meas)
        assert np.array_equal(f_fw, f_want) and np.array_equal(s_fw.command, s_want.command)
    assert not np.array_equal(s_fw.command, s_raw.command)  # the filter acted
    (ack,), _, _ = fw.handle(plain, 0.0, d)
    assert fw.controller.command_tau is None and not ack.options & bit


def test_realtime_scheduling_is_asked_for_and_reported_truthfully():
    # in a child process: SCHED_FIFO must not leak into this test run
    code = ("import os, threading, time\n"
            "from jaxauv.hil import realtime\n"
            "t = threading.Thread(target=time.sleep, args=(2,)); t.start()\n"
            "said = realtime.request(5)\n"
            "fifo = [os.sched_getscheduler(i) == os.SCHED_FIFO for i in (0, t.native_id)]\n"
            "prio = os.sched_getparam(0).sched_priority\n"
            "print(said); print(fifo[0], fifo[1], prio)\n")
    env = {**os.environ, "PYTHONPATH": str(H.ROOT)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    said, policy = out.stdout.strip().splitlines()
    main_fifo, thread_fifo, prio = policy.split()
    if said.startswith("SCHED_FIFO"):  # root or CAP_SYS_NICE: every thread, the one started first included
        assert said.startswith("SCHED_FIFO 5 on ") and int(said.split()[3]) >= 2
        assert (main_fifo, thread_fifo, prio) == ("True", "True", "5")
    else:  # refused: the loop goes on at normal priority and says why
        assert said.startswith("normal priority: SCHED_FIFO was refused")
        assert (main_fifo, thread_fifo) == ("False", "False")


def test_trajectory_log_fsyncs_off_the_loop_thread(tmp_path, monkeypatch):
    import threading

    from jaxauv.hil import host

    calls = []
    real = os.fsync
    monkeypatch.setattr(host.os, "fsync", lambda fd: (calls.append(threading.current_thread().name), real(fd)))
    log = host.CsvLog(tmp_path / "trajectory.csv")
    row = host._Row(0.0, np.zeros(6), np.zeros(6), np.zeros(7), np.zeros(5), np.zeros(6))
    start = time.monotonic()
    while time.monotonic() - start < 1.3:  # a loop writing a row every 10 ms for 1.3 s
        log.write(row, np.zeros(len(host.RAW_COLUMNS)))
        time.sleep(0.01)
    assert "csv-fsync" in calls and threading.current_thread().name not in calls  # the loop never waits on disk
    log.close()
    assert calls[-1] == threading.current_thread().name  # the last rows reach the disk at close
    assert len((tmp_path / "trajectory.csv").read_text().splitlines()) > 100


def test_firmware_rate_axes_without_io(world):
    """The emulated firmware takes the rate axes from GAINS_SET as the C firmware does: surge's bit and a rate
    without derivative on measurement are refused; accepted, its controller is the scenario's with
    derivative_from_rate on those axes, fed the estimator's rates, and a NaN rate holds that axis (a fault)."""
    import jax.numpy as jnp

    from jaxauv.hil.virtual_due import Firmware

    fw, d = Firmware(world), P.Decoder()
    good = world.gains_message()
    assert good.rate_axes == 0
    for bad in (dataclasses.replace(good, rate_axes=1),  # surge: no measured rate
                dataclasses.replace(good, rate_axes=8, options=good.options & ~M.GAIN_OPTIONS["derivative_on_measurement"])):
        (nak,), _, _ = fw.handle(bad, 0.0, d)
        assert isinstance(nak, P.Nak) and nak.reason == M.NAK_REASON["invalid_value"]
    axes = M.RATE_AXES["sway"] | M.RATE_AXES["yaw"]
    (ack,), _, _ = fw.handle(dataclasses.replace(good, rate_axes=axes), 0.0, d)
    assert isinstance(ack, P.GainsAck) and ack.rate_axes == axes
    assert fw.controller.derivative_from_rate == (False, True, False, False, True)
    want = dataclasses.replace(world.controller, derivative_from_rate=(False, True, False, False, True))
    s_fw = world.controller_state_for(fw.controller)
    assert s_fw.pid.filter[1] == 0 and s_fw.pid.filter[4] == 0  # filtered rates start at rest
    s_want = s_fw
    sp = jnp.asarray([0.1, 0.05, -0.05, 0.1, -0.2], world.dtype)
    meas = jnp.zeros(5, world.dtype)
    rate = jnp.asarray([jnp.nan, 0.02, 0.0, 0.0, -0.05], world.dtype)
    for _ in range(3):
        s_fw, f_fw = world.control(s_fw, sp, meas, fw.controller, rate)
        s_want, f_want = world.control(s_want, sp, meas, want, rate)  # the same compiled path: bit for bit
        assert np.array_equal(f_fw, f_want) and np.array_equal(s_fw.pid.filter, s_want.pid.filter)
    # the filtered rate is the rate's low-pass from rest: x_f = -r (1 - (1 - N Ts)^k), within float32 rounding
    nts = np.asarray(world.controller.gains.N, np.float64) * world.period
    for i in (1, 4):
        want_f = -float(rate[i]) * (1 - (1 - nts[i]) ** 3)
        assert float(s_fw.pid.filter[i]) == pytest.approx(want_f, rel=1e-5) and want_f != 0
    assert s_fw.faults == 0
    held, _ = world.control(s_fw, sp, meas, fw.controller, rate.at[4].set(jnp.nan))
    assert held.pid.filter[4] == s_fw.pid.filter[4] and held.faults == 1
    with pytest.raises(ValueError, match="rate"):
        world.control(s_fw, sp, meas, fw.controller)
