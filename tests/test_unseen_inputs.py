"""Inputs the shipped files never exercise: each test pins one defect found by feeding the tool
files of a user's own (other pipes, currents, gains, spreads, unreadable files), and fails on the
code before its fix.  Most of them stop at input checking (no closed loop is compiled)."""

import pathlib

import numpy as np

import pytest

from jaxauv import cli


def _error(capsys, argv):
    code = cli.main(argv)
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return code, err


# ------------------------------------------------------------ files that cannot be read as text

@pytest.mark.parametrize("kind", ["directory", "binary"])
def test_unreadable_files_are_one_line_errors_naming_that_file(tmp_path, capsys, kind):
    bad = tmp_path / "input"
    if kind == "directory":
        bad.mkdir()
        fragment = f"{bad}: is a directory, not a file"
    else:
        bad.write_bytes(b"\xff\xfe\x00binary")
        fragment = f"{bad}: not a UTF-8 text file"
    scenario = tmp_path / "s.toml"
    scenario.write_text("[setpoint]\nyaw_deg = 5.0\n")
    outputs = [tmp_path / "g.json", tmp_path / "c.json", tmp_path / "study"]
    for argv in (["evaluate", "--scenario", str(bad)],
                 ["evaluate", "--scenario", str(scenario), "--gains", str(bad)],
                 ["tune", "--scenario", str(bad), "--out", str(outputs[0])],
                 ["identify", "--log", str(bad), "--out", str(outputs[1])],
                 ["robustness", "--scenario", str(scenario), "--spread", str(bad), "--samples", "2",
                  "--out", str(outputs[2])]):
        code, err = _error(capsys, argv)
        # the message names the unreadable file, never the scenario beside it
        assert code == 2 and fragment in err, (argv, err)
    assert not any(p.exists() for p in outputs)


# ------------------------------------------------------------ gains at the edges of their range

def _gains_file(tmp_path, axis, key, value):
    import json

    from jaxauv import io

    table = io.recommended_gains().to_dict()
    table[axis][key] = value
    path = tmp_path / f"g_{axis}_{key}.json"
    path.write_text(json.dumps(table))
    return path


@pytest.mark.parametrize("value,fragment", [
    (20.0, "N*Ts"),  # N Ts = 2 exactly at the file's 0.1 s: the float32 period 0.099999994 let it through
    (1e-300, "pitch.N: 1e-300 underflows float32"),  # positive in the file, 0 in the run
])
def test_derivative_filter_at_its_limits_is_refused(tmp_path, capsys, value, fragment):
    scenario = tmp_path / "s.toml"
    scenario.write_text("[simulation]\nduration_s = 0.1\ndt_s = 0.01\ncontrol_period_s = 0.1\n")
    gains = _gains_file(tmp_path, "pitch", "N", value)
    code, err = _error(capsys, ["evaluate", "--scenario", str(scenario), "--gains", str(gains)])
    assert code == 2 and str(gains) in err and fragment in err
    # just inside the limit is accepted: 19.9 * 0.1 = 1.99, at the run's float32 period as at the file's
    import numpy as np

    accepted = cli._gains(str(_gains_file(tmp_path, "pitch", "N", 19.9)), float(np.float32(0.01) * 10))
    assert float(np.asarray(accepted.N)[3]) == pytest.approx(19.9)


# ------------------------------------------------------------ headings across +-180 deg

def _turn(start_deg, end_deg, setpoint_deg, n=200, period=0.1):
    """A synthetic record: yaw goes first-order from start to end (deg), setpoint as the file wrote it."""
    import types

    import jax.numpy as jnp
    import numpy as np

    t = np.arange(n) * period
    yaw = np.radians(start_deg + (end_deg - start_deg) * (1.0 - np.exp(-t / 1.5)))
    eta = np.zeros((n, 6))
    eta[:, 5] = yaw
    sp = np.zeros((n, 5))
    sp[:, 4] = np.radians(setpoint_deg)
    f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return types.SimpleNamespace(t=f(t), eta=f(eta), nu=f(np.zeros((n, 6))), setpoint=f(sp),
                                 wall_clearance=f(np.full(n, 0.3)), contact_force=f(np.zeros(n)),
                                 pump_flows=f(np.zeros((n, 7))), fix_valid=jnp.ones(n, bool),
                                 faults=jnp.zeros((), jnp.int32))


def test_yaw_metrics_follow_the_short_turn_the_controller_makes(tmp_path):
    """From 170 deg to a -170 deg setpoint the controller (its yaw error wrapped to +-180) turns 20 deg to
    190 deg; the metrics measured a -340 deg step that never rose (error -360 deg)."""
    import numpy as np

    from jaxauv.evaluate import trajectory_metrics
    from jaxauv.metrics import step_info

    traj = _turn(170.0, 190.0, -170.0)
    got = trajectory_metrics(traj)["yaw"]
    ref = step_info(np.asarray(traj.t, np.float64), np.degrees(np.asarray(traj.eta[:, 5], np.float64)), 170.0, 190.0)
    assert got["settling_time_s"] == pytest.approx(float(ref.settling_time), abs=1e-4)
    assert got["rise_time_s"] == pytest.approx(float(ref.rise_time), abs=1e-4)
    # the analytic first order: 90 % at 1.5 ln 10 s, 10 % at 1.5 ln(10/9) s
    assert got["rise_time_s"] == pytest.approx(1.5 * np.log(9.0), abs=0.02)
    assert abs(got["steady_state_error_deg"]) < 0.01
    # a setpoint a whole turn away from the start is no step at all
    assert trajectory_metrics(_turn(0.0, 0.0, 360.0))["yaw"] is None

    # the robustness study measures the same way (its chunk metrics, on the same record, uncompiled)
    from jaxauv.io import recommended_gains
    from jaxauv.robustness.study import Study, spec_from_files

    scenario = tmp_path / "s.toml"
    scenario.write_text("[initial]\nyaw_deg = 170.0\n[setpoint]\nyaw_deg = -170.0\n[sensors]\nenabled = false\n"
                        "[simulation]\nduration_s = 20.0\n")
    spread = tmp_path / "u.toml"
    spread.write_text("[vehicle.mass_kg]\ndistribution = \"uniform\"\npercent = 5\n")
    study = Study(spec_from_files(scenario, spread, recommended_gains(), 2, 2))
    assert study.stepped == ("yaw",) and study.env_lo[0] < 170.0 < 190.0 < study.env_hi[0]
    metrics, _ = study._metrics(traj, None)
    names = study.metric_names
    assert float(metrics[names.index("yaw.settling_time_s")]) == pytest.approx(got["settling_time_s"], abs=1e-3)
    assert abs(float(metrics[names.index("yaw.steady_state_error_deg")])) < 0.01
    whole_turn = tmp_path / "whole_turn.toml"
    whole_turn.write_text("[setpoint]\nyaw_deg = 360.0\npitch_deg = 5.0\n[simulation]\nduration_s = 5.0\n")
    # a whole turn of yaw is no step for the study either
    assert Study(spec_from_files(whole_turn, spread, recommended_gains(), 2, 2)).stepped == ("pitch",)


# ------------------------------------------------------------ values the run cannot represent, refused by key

@pytest.mark.parametrize("text,fragment", [
    # a random walk of negative intensity: refused inside the IMU as 'imu.attitude_drift [rad/sqrt(s)]'
    ("[sensors]\nimu_drift_deg_per_sqrt_s = [-0.01, 0.0, 0.0]\n",
     "[sensors] imu_drift_deg_per_sqrt_s: a random-walk intensity must be >= 0"),
    # inside the documented 0.001-60 s, but RK4 at dt 0.01 s is unstable below 0.0036 s: exit 3, non-finite
    ("[vehicle]\npump_time_constant_s = 0.002\n", "[vehicle] pump_time_constant_s: the 0.002 s pump lag needs dt_s"),
    ("[vehicle]\npump_time_constant_s = 0.01\n[simulation]\ndt_s = 0.05\ncontrol_period_s = 0.1\n",
     "[vehicle] pump_time_constant_s: the 0.01 s pump lag needs dt_s <= 0.0278 s"),
    # pitch beyond the Euler singularity ran silently (200 deg 'settled' nowhere)
    ("[setpoint]\npitch_deg = 200.0\n", "[setpoint] pitch_deg: 200 deg is at or beyond +-90 deg"),
    ("[initial]\npitch_deg = -90.0\n", "[initial] pitch_deg: -90 deg is at or beyond +-90 deg"),
    # 250 times the full surge speed (a cm/s slip) ran 60 s toward a speed the pumps cannot give
    ("[setpoint]\nsurge_mps = 50.0\n", "[setpoint] surge_mps: 50 is implausible (expected -2 to 2"),
    # a typo'd estimator passed while the chain was off, to fail only once it was turned back on
    ("[sensors]\nenabled = false\nestimator = \"ekf\"\n", "[sensors] estimator: 'ekf' is not one of"),
])
def test_scenario_values_the_run_cannot_take_name_their_key(tmp_path, capsys, text, fragment):
    path = tmp_path / "s.toml"
    path.write_text("[simulation]\nduration_s = 0.2\n" + text if "[simulation]" not in text else text)
    code, err = _error(capsys, ["evaluate", "--scenario", str(path)])
    assert code == 2 and f"{path}: {fragment}" in err


def test_tuning_cases_pitch_is_checked_too(tmp_path, capsys):
    path = tmp_path / "t.toml"
    path.write_text("[tuning]\ntune = [\"pitch\"]\n[targets.pitch]\novershoot_pct = 5.0\n"
                    "[[cases]]\nname = \"flip\"\npitch_deg = 95.0\n")
    code, err = _error(capsys, ["tune", "--scenario", str(path), "--out", str(tmp_path / "g.json")])
    assert code == 2 and "[cases[0]] pitch_deg: 95 deg is at or beyond +-90 deg" in err
    assert not (tmp_path / "g.json").exists()


@pytest.mark.parametrize("text,fragment", [
    # the scenario file refuses 5000 kg and 5 m/s; a spread reached them without a word
    ("[vehicle.mass_kg]\ndistribution = 'uniform'\nlow = 0.01\nhigh = 5000.0\n",
     "[vehicle.mass_kg]: every value must be within the scenario file's plausible 0.1 to 1000"),
    ("[environment.current_mps]\ndistribution = 'uniform'\nlow = -5.0\nhigh = 5.0\n",
     "[environment.current_mps]: every value must be within the scenario file's plausible -2 to 2"),
    ("[initial.pitch_deg]\ndistribution = 'uniform'\nlow = -100.0\nhigh = 10.0\n",
     "[initial.pitch_deg]: every value must be inside +-90 deg"),
    # a pump lag the scenario's dt_s = 0.01 s cannot step: non-finite runs counted as failures
    ("[vehicle.pump_time_constant_s]\ndistribution = 'uniform'\nlow = 0.002\nhigh = 0.3\n",
     "[vehicle.pump_time_constant_s]: reaches 0.002 s, below the 0.0036 s"),
])
def test_spreads_stay_inside_what_a_scenario_may_hold(tmp_path, capsys, text, fragment):
    scenario = tmp_path / "s.toml"
    scenario.write_text("[setpoint]\nyaw_deg = 5.0\n[simulation]\nduration_s = 1.0\n")
    spread = tmp_path / "u.toml"
    spread.write_text(text)
    out = tmp_path / "out"
    code, err = _error(capsys, ["robustness", "--scenario", str(scenario), "--spread", str(spread),
                                "--samples", "2", "--out", str(out)])
    assert code == 2 and f"{spread}: {fragment}" in err
    assert not out.exists()


# ------------------------------------------------------------ logs for identify

def _log_text(sep=",", extra=None):
    from jaxauv.io import CSV_COLUMNS

    header = list(CSV_COLUMNS[:20]) + ([extra] if extra else [])
    rows = [[f"{0.1 * k:.1f}"] + [str(0.001 * k + j) for j in range(1, len(header))] for k in range(5)]
    return "\n".join(sep.join(r) for r in [header] + rows) + "\n"


def test_logs_with_a_twice_named_column_or_another_separator_are_refused(tmp_path):
    from jaxauv.io import ConfigError, read_trajectory_csv

    path = tmp_path / "log.csv"
    path.write_text(_log_text(extra="y_m"))  # a second y_m: it replaced the first without a word
    with pytest.raises(ConfigError, match=r"log.csv: y_m: column appears twice in the header"):
        read_trajectory_csv(path)
    path.write_text(_log_text(sep=";"))  # a spreadsheet's export: the whole row was one column
    with pytest.raises(ConfigError, match=r"log.csv: row 1: columns separated by ';'"):
        read_trajectory_csv(path)
    path.write_text(_log_text())
    log = read_trajectory_csv(path)
    assert log["y_m"][2] == pytest.approx(2.002) and log["t_s"][-1] == pytest.approx(0.4)


def test_a_tuning_cases_current_has_the_scenarios_bounds(tmp_path, capsys):
    path = tmp_path / "t.toml"
    path.write_text("[tuning]\ntune = [\"yaw\"]\n[targets.yaw]\novershoot_pct = 5.0\n"
                    "[[cases]]\nname = \"flood\"\nyaw_deg = 5.0\ncurrent_mps = [9.0, 0.0, 0.0]\n")
    code, err = _error(capsys, ["tune", "--scenario", str(path), "--out", str(tmp_path / "g.json")])
    assert code == 2 and f"{path}: [cases[0]] current_mps: 9 is implausible (expected -2 to 2" in err
    path.write_text(path.read_text().replace("current_mps = [9.0, 0.0, 0.0]", "surge_mps = -5.0"))
    code, err = _error(capsys, ["tune", "--scenario", str(path), "--out", str(tmp_path / "g.json")])
    assert code == 2 and f"{path}: [cases[0]] surge_mps: -5 is implausible (expected -2 to 2" in err


def test_the_hardware_path_refuses_the_hold_mode_by_its_key_and_takes_the_rate_derivative(tmp_path, capsys):
    """The firmware runs the derivative from the measured rate (export-c, deploy and the HIL world take
    it) but has no hold mode: that is refused by its key, before any port or child process opens."""
    from jaxauv.hil.export_c import check_supported  # export-c and pil (export-c runs in a child process)
    from jaxauv.io import load_scenario

    path = tmp_path / "s.toml"
    path.write_text("[controller]\nderivative_from_rate = [\"pitch\"]\n[simulation]\nduration_s = 2.0\n")
    check_supported(load_scenario(path)[1])  # no error: the firmware has the rate form
    path.write_text("[controller]\nhold_band = {yaw_deg = 0.1}\n[simulation]\nduration_s = 2.0\n")
    code, err = _error(capsys, ["virtual-due", "--scenario", str(path)])
    assert code == 2 and f"{path}: [controller] hold_band: the hardware path" in err, err
    with pytest.raises(ValueError, match=r"^\[controller\] hold_band: the firmware has no hold mode"):
        check_supported(load_scenario(path)[1])


# ------------------------------------------------------------ outputs that cannot be written

def test_outputs_in_the_way_are_refused_before_any_work(tmp_path, capsys):
    """A file where --out's folder goes was a FileExistsError / NotADirectoryError traceback (exit 1),
    for tune and identify only after the whole fit."""
    blocker = tmp_path / "taken"
    blocker.write_text("not a folder\n")
    scenario = tmp_path / "s.toml"
    scenario.write_text("[setpoint]\nyaw_deg = 5.0\n[simulation]\nduration_s = 0.2\n")
    tuning = tmp_path / "t.toml"
    tuning.write_text("[tuning]\ntune = [\"yaw\"]\n[targets.yaw]\novershoot_pct = 5.0\n")
    log = tmp_path / "log.csv"
    log.write_text(_log_text())
    cases = [(["simulate", "--scenario", str(scenario), "--out", str(blocker)], "exists and is not a directory"),
             (["simulate", "--scenario", str(scenario), "--out", str(blocker / "sub")],
              f"{blocker} is a file, not a directory"),
             (["tune", "--scenario", str(tuning), "--out", str(tmp_path / "nowhere" / "g.json")],
              f"the directory {tmp_path / 'nowhere'} does not exist"),
             (["tune", "--scenario", str(tuning), "--out", str(tmp_path)], "is a directory; give a file name"),
             (["identify", "--log", str(log), "--out", str(blocker / "c.json")], "is a file, not a directory"),
             (["robustness", "--scenario", str(scenario), "--spread", str(scenario), "--samples", "2",
               "--out", str(blocker)], "exists and is not a directory")]
    for argv, fragment in cases:
        code, err = _error(capsys, argv)
        assert code == 2 and "--" in err and fragment in err, (argv, err)
    assert blocker.read_text() == "not a folder\n"


def test_a_percent_of_a_zero_scenario_value_says_so(tmp_path):
    from jaxauv.io import ConfigError
    from jaxauv.robustness.spread import load_spread

    spread = tmp_path / "u.toml"
    spread.write_text("[initial.y_m]\ndistribution = 'uniform'\npercent = 10\n")  # the default start y = 0
    with pytest.raises(ConfigError, match=r"\[initial.y_m\] percent: the scenario's value is 0.0, a percentage of 0 "
                                          r"is no spread; give high and low"):
        load_spread(spread, {})
    spread.write_text("[initial.y_m]\ndistribution = 'uniform'\npercent = 10\n")
    q = load_spread(spread, {"initial": {"y_m": 0.05}}).quantities[0]
    assert q.params["low"][0] == pytest.approx(0.045) and q.params["high"][0] == pytest.approx(0.055)


def test_tuner_check_measures_a_yaw_step_across_180_the_short_way():
    """verify (the tuners' hard check) measured a 170 -> -170 deg yaw case against the literal -340 deg
    step and reported it never settling, while the controller turns 20 deg to 190 deg; now it reads the
    step the controller makes, the same figures as step_info on the simulated heading towards 190 deg."""
    import jaxauv
    from jaxauv.tune import Targets, make_batch, verify

    v = jaxauv.paper_vehicle()
    sc = jaxauv.make_scenario((0, 0, 0, 0, np.radians(-170)), eta0=(0, 0, 0, 0, 0, np.radians(170)), duration=12.0,
                              pipe_diameter=0.8)
    t = Targets.from_dict({"yaw": {"overshoot_pct": 10.0, "settling_time_s": 11.0}})
    report = verify(jaxauv.recommended_gains(), make_batch([("yaw", sc, t)], [("paper", v)], [0]))
    tr = jaxauv.simulate(v, jaxauv.recommended_gains(), sc)
    own = jaxauv.step_info(tr.t, tr.eta[:, 5], np.radians(170), np.radians(190))
    assert bool(report.meets[0])
    assert float(report.settling_time_s[0, 4]) == pytest.approx(float(own.settling_time), abs=1e-4)
    assert float(report.overshoot_pct[0, 4]) == pytest.approx(float(own.overshoot), abs=1e-3)


def test_tuning_loss_reads_a_yaw_case_across_180_as_the_short_turn():
    """The smooth loss tracked a 170 -> -170 deg case as a -340 deg step: its residuals measured a response
    the controller never makes.  Now the case -170 deg and the same heading written 190 deg give the same
    loss (the controller turns the same 20 deg for both)."""
    import jax
    import jaxauv
    from jaxauv.tune import LossConfig, Targets, batch_losses, for_gradients, make_batch

    v = jaxauv.paper_vehicle()
    t = Targets.from_dict({"yaw": {"overshoot_pct": 10.0, "settling_time_s": 8.0}})
    cases = [(name, for_gradients(jaxauv.make_scenario((0, 0, 0, 0, np.radians(sp)), eta0=(0, 0, 0, 0, 0, np.radians(170)),
                                                      duration=10.0, pipe_diameter=0.8)), t)
             for name, sp in (("across", -170.0), ("written 190", 190.0))]
    losses, _ = jax.jit(lambda g, b: batch_losses(g, b, LossConfig()))(jaxauv.recommended_gains(),
                                                                        make_batch(cases, [("paper", v)], [0]))
    a, b = (float(x) for x in np.asarray(losses))
    assert np.isfinite(a) and b > 0
    assert a == pytest.approx(b, rel=1e-4)
