"""File formats and the command line: documented outputs and one-line errors with exit status 2."""

import json
import subprocess
import sys

import numpy as np
import pytest

from jaxauv import cli
from jaxauv.io import CSV_COLUMNS, ConfigError, load_scenario

GOOD = """
[vehicle]
coefficients = "paper"
[environment]
current_mps = [-0.05, 0.0, 0.0]
[simulation]
duration_s = 3.0
dt_s = 0.01
control_period_s = 0.1
[setpoint]
surge_mps = 0.0
sway_m = 0.1
heave_m = -0.1
yaw_deg = 5.0
pitch_deg = 10.0
[controller]
logic = "hard"
smoothing = 0.05
mixer = "clip"
"""


def write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


def test_scenario_loads_in_si(tmp_path):
    # (yaw 30 deg: the 1.15 m hull cannot lie across the 0.8 m pipe at 90 deg, which is refused)
    vehicle, sc = load_scenario(write(tmp_path, "s.toml", GOOD + "[initial]\nyaw_deg = 30.0\nz_m = 0.05\n"))
    np.testing.assert_allclose(np.asarray(sc.setpoint), [0, 0.1, -0.1, np.radians(10), np.radians(5)], rtol=1e-6)
    assert sc.ticks == 30 and sc.substeps == 10
    assert float(sc.eta0[5]) == pytest.approx(np.pi / 6, rel=1e-6) and float(sc.eta0[2]) == pytest.approx(0.05)
    assert float(vehicle.hydro.Y_vv) == pytest.approx(-47.4)


def test_command_filter_key_is_one_or_five_time_constants(tmp_path):
    _, plain = load_scenario(write(tmp_path, "a.toml", GOOD))
    _, one = load_scenario(write(tmp_path, "b.toml", GOOD + "command_filter_s = 0.3\n"))
    _, five = load_scenario(write(tmp_path, "c.toml", GOOD + "command_filter_s = [0, 0.1, 0.2, 0.3, 0.4]\n"))
    assert plain.command_filter is None
    np.testing.assert_allclose(np.asarray(one.command_filter), [0.3] * 5, rtol=1e-7)
    np.testing.assert_allclose(np.asarray(five.command_filter), [0, 0.1, 0.2, 0.3, 0.4], rtol=1e-7)


def test_derivative_from_rate_key(tmp_path):
    _, plain = load_scenario(write(tmp_path, "a.toml", GOOD))
    _, every = load_scenario(write(tmp_path, "b.toml", GOOD + "derivative_from_rate = true\n"))
    _, some = load_scenario(write(tmp_path, "c.toml", GOOD + 'derivative_from_rate = ["pitch", "yaw"]\n'))
    assert plain.derivative_from_rate == (False,) * 5
    assert every.derivative_from_rate == (False, True, True, True, True)
    assert some.derivative_from_rate == (False, False, False, True, True)
    for text, words in (('derivative_from_rate = ["surge"]\n', "no measured rate"),
                        ("derivative_from_rate = 1\n", "expected true, false"),
                        ("derivative_from_rate = true\nderivative_on_measurement = false\n",
                         "derivative_on_measurement"),
                        ('derivative_from_rate = ["sway"]\n[sensors]\nestimator = "sliding"\n', "Kalman velocity")):
        with pytest.raises(ConfigError, match=words) as err:
            load_scenario(write(tmp_path, "bad.toml", GOOD + text))
        assert "bad.toml: [controller] derivative_from_rate" in str(err.value)


def test_vehicle_overrides_take_either_sign(tmp_path):
    v1, _ = load_scenario(write(tmp_path, "a.toml", GOOD.replace('coefficients = "paper"',
                                'coefficients = "ref18"\nX_uu = 2.0\nZ_ww = -30.0\nmass_kg = 2.6\nL_J_m = 0.25')))
    assert float(v1.hydro.X_uu) == pytest.approx(-2.0) and float(v1.hydro.Z_ww) == pytest.approx(-30.0)
    assert float(v1.hydro.Y_vv) == pytest.approx(-20.57)  # the rest of ref18
    assert float(v1.mass) == pytest.approx(2.6) and float(v1.jets.lever) == pytest.approx(0.25)


BAD_SCENARIOS = [
    ("[simulation\nduration_s = 1", "malformed TOML"),
    (GOOD + "[extra]\nx = 1\n", "[extra]: unknown section"),
    (GOOD.replace("sway_m = 0.1", "sway_m = 0.1\nroll_deg = 3.0"), "[setpoint] roll_deg: unknown key"),
    (GOOD.replace("yaw_deg = 5.0", "yaw_rad = 0.08"), "[setpoint] yaw_rad: wrong unit"),
    (GOOD.replace("duration_s = 3.0", "duration_s = -3.0"), "[simulation] duration_s: must be > 0"),
    (GOOD.replace("control_period_s = 0.1", "control_period_s = 0.105"), "control_period_s"),
    (GOOD.replace('coefficients = "paper"', 'coefficients = "ref99"'), "[vehicle] coefficients: unknown set"),
    (GOOD.replace('coefficients = "paper"', 'coefficients = "paper"\nmass_kg = -1.0'), "[vehicle] mass_kg"),
    (GOOD.replace('coefficients = "paper"', 'coefficients = "paper"\nY_vv = nan'), "[vehicle] Y_vv: must be finite"),
    (GOOD.replace('mixer = "clip"', 'mixer = "blend"'), "[controller] mixer"),
    (GOOD.replace("current_mps = [-0.05, 0.0, 0.0]", "current_mps = [-0.05, 0.0]"), "[environment] current_mps"),
    (GOOD + "command_filter_s = -0.1\n", "[controller] command_filter_s: -0.1 s is outside 0 to 60 s"),
    (GOOD + "command_filter_s = [0.1, 0.2]\n", "[controller] command_filter_s: expected a list of 5 numbers"),
    (GOOD + 'command_filter_s = "0.3"\n', "[controller] command_filter_s: expected a number"),
    (GOOD + "command_filter_s = 300\n", "[controller] command_filter_s: 300 s is outside 0 to 60 s"),
]


@pytest.mark.parametrize("text,fragment", BAD_SCENARIOS)
def test_bad_scenarios_name_file_and_key(tmp_path, capsys, text, fragment):
    path = write(tmp_path, "bad.toml", text)
    with pytest.raises(ConfigError) as err:
        load_scenario(path)
    assert str(path) in str(err.value) and fragment in str(err.value)
    out = tmp_path / "out"
    code = cli.main(["simulate", "--scenario", path, "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 2
    assert captured.err.count("\n") == 1 and "Traceback" not in captured.err and fragment in captured.err
    assert not out.exists()  # nothing half-written


GAINS = {"surge": {"P": 1, "I": 0.5, "D": 0, "N": 10}, "sway": {"P": 10, "I": 0.1, "D": 100, "N": 10},
         "heave": {"P": 10, "I": 0.1, "D": 100, "N": 10}, "pitch": {"P": 20, "I": 1, "D": 80, "N": 10},
         "yaw": {"P": 40, "I": 1, "D": 120, "N": 10}}


@pytest.mark.parametrize("text,fragment", [
    ("{not json", "malformed JSON"),
    (json.dumps(GAINS).replace('"I": 0.1', '"I": NaN', 1), "non-finite"),
    (json.dumps({k: v for k, v in GAINS.items() if k != "yaw"}), "yaw: missing axis"),
    (json.dumps({**GAINS, "roll": GAINS["yaw"]}), "roll: unknown axis"),
    (json.dumps({**GAINS, "yaw": {**GAINS["yaw"], "Kp": 1}}), "yaw.Kp: unknown gain"),
    (json.dumps({**GAINS, "yaw": {**GAINS["yaw"], "N": 30}}), "N * Ts"),
    (json.dumps({**GAINS, "yaw": {**GAINS["yaw"], "P": "big"}}), "yaw.P: expected a number"),
    (json.dumps({**GAINS, "surge": {**GAINS["surge"], "P": 1e39}}), "surge.P: 1e+39 overflows float32"),
])
def test_bad_gains(tmp_path, capsys, text, fragment):
    scen = write(tmp_path, "s.toml", GOOD)
    gains = write(tmp_path, "g.json", text)
    code = cli.main(["evaluate", "--scenario", scen, "--gains", gains, "--json"])
    err = capsys.readouterr().err
    assert code == 2 and fragment in err and "g.json" in err and err.count("\n") == 1


def test_simulate_writes_csv_metrics_and_figures(tmp_path, capsys):
    scen = write(tmp_path, "s.toml", GOOD)
    gains = write(tmp_path, "g.json", json.dumps(GAINS))
    out = tmp_path / "run"
    assert cli.main(["simulate", "--scenario", scen, "--gains", gains, "--out", str(out)]) == 0
    lines = (out / "trajectory.csv").read_text().splitlines()
    assert lines[:2] == ["# current_mps = [-0.05, 0.0, 0.0]", "# sensors = true"]  # what the log was taken in
    header = lines[2].split(",")
    assert header == CSV_COLUMNS and header[:13] == ["t_s", "x_m", "y_m", "z_m", "roll_deg", "pitch_deg",
                                                      "yaw_deg", "u_mps", "v_mps", "w_mps", "p_dps", "q_dps", "r_dps"]
    data = np.loadtxt(out / "trajectory.csv", delimiter=",", skiprows=3)
    assert data.shape == (30, len(CSV_COLUMNS))
    np.testing.assert_allclose(data[-1, 23:25], [10.0, 5.0])  # setpoints in degrees
    assert np.all((data[:, 13:20] >= 0) & (data[:, 13:20] <= 0.03 + 1e-9))  # L/s
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["surge"] is None  # no step on surge
    assert set(metrics["pitch"]) == {"rise_time_s", "settling_time_s", "settling_band_pct", "overshoot_pct",
                                     "peak_deg", "peak_time_s", "steady_state_error_deg"}
    assert set(metrics["sway"]) >= {"peak_m", "steady_state_error_m"}
    assert metrics["pitch"]["settling_band_pct"] == 2.0 and len(metrics["pump_activity_pct"]) == 7
    for name in ("states.png", "flows.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_jets_and_openloop_json(capsys):
    assert cli.main(["jets", "--json"]) == 0
    table = json.loads(capsys.readouterr().out)
    assert table["+Y"] == pytest.approx([0.840896, 0, 1, 0.840896, 0, 1, 0], abs=1e-6)
    assert table["-X"] == [0.0] * 7
    assert cli.main(["openloop", "--json"]) == 0
    ol = json.loads(capsys.readouterr().out)
    assert set(ol) == {"surge_mps", "sway_mps", "heave_mps", "pitch_dps", "yaw_dps"}
    assert ol["pitch_dps"] == pytest.approx(6.25, rel=0.05) and ol["surge_mps"] == pytest.approx(0.2, rel=0.05)


def test_console_script_exit_status(tmp_path):
    """The real entry point: status 2, one line on stderr, no traceback."""
    bad = write(tmp_path, "bad.toml", GOOD.replace("duration_s = 3.0", "duration_min = 3.0"))
    r = subprocess.run([sys.executable, "-m", "jaxauv.cli", "evaluate", "--scenario", bad], capture_output=True,
                       text=True)
    assert r.returncode == 2
    assert r.stderr.strip().startswith("jaxauv: error:") and "duration_min: wrong unit" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("extra,fragment", [
    ("[sensors]\nenabled = 1\n", "[sensors] enabled: expected true or false"),
    ("[sensors]\nestimator = \"median\"\n", "[sensors] estimator"),
    ("[sensors]\nsonar_dropout = 1.5\n", "[sensors] sonar_dropout"),
    ("[sensors]\nsonar_period_s = 0.15\n", "[sensors] sonar_period_s"),
    ("[sensors]\nsonar_noise_mm = 2.0\n", "[sensors] sonar_noise_mm: wrong unit"),
    ("[sensors]\nseed = -1\n", "[sensors] seed"),
])
def test_bad_sensor_sections(tmp_path, extra, fragment):
    path = write(tmp_path, "s.toml", GOOD + extra)
    with pytest.raises(ConfigError) as err:
        load_scenario(path)
    assert fragment in str(err.value)


def test_sensor_section_builds_the_chain(tmp_path):
    from jaxauv.io import load_scenario_with_seed

    path = write(tmp_path, "s.toml", GOOD.replace("[environment]", "[environment]\npipe_diameter_m = 0.6")
                 + "[sensors]\nseed = 5\nestimator = \"sliding\"\nsonar_period_s = 0.2\nangle_errors_deg = [1, 0, 0]\n")
    _, sc, seed = load_scenario_with_seed(path)
    assert seed == 5 and sc.sensors.estimator == "sliding" and sc.sensors.sonar_every == 2
    assert float(sc.pipe.diameter) == pytest.approx(0.6)
    assert float(sc.sensors.sonars.angle_errors[0]) == pytest.approx(np.radians(1.0))
    _, off = load_scenario(write(tmp_path, "p.toml", GOOD + "[sensors]\nenabled = false\n"))
    assert off.sensors is None
