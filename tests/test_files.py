"""A new user's first hour: the README's Python block as printed, CLI and API agreeing on a file, logs that
``jaxauv identify`` reads back (jitter, the current, a fit it refuses), files and messages a person can read.

One module-scoped pair of scenario files (a vehicle of the ref16 set in a -0.05 m/s current, no
[sensors] section, so the sensor chain is on with seed 0) serves every closed-loop test: the README's
``simulate`` of S.toml, the CLI's runs of S.toml and S2.toml and ``evaluate`` share one compile.
"""

import json
import pathlib
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxauv
from jaxauv import cli, identify, io
from jaxauv.vehicle import COEFFICIENT_SETS

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
# Two commands that step every axis of a ref16 vehicle in the opposing current (docs/model.md §12).
SCENARIO = """[vehicle]
coefficients = "ref16"
[environment]
current_mps = [-0.05, 0.0, 0.0]
pipe_diameter_m = 0.8
[simulation]
duration_s = 20.0
[setpoint]
surge_mps = {surge}
sway_m = {sway}
heave_m = {heave}
pitch_deg = {pitch}
yaw_deg = {yaw}
"""
COMMANDS = (dict(surge=0.05, sway=0.1, heave=-0.1, pitch=10.0, yaw=5.0),
            dict(surge=0.1, sway=-0.1, heave=0.1, pitch=-10.0, yaw=-8.0))
DAMPING = ("X_uu", "Y_vv", "Z_ww", "M_qq", "N_rr")


def _block(language, after):
    """The first ```language block of the README after the heading ``after``."""
    text = README[README.index(after):]
    return re.search(rf"```{language}\n(.*?)```", text, re.S).group(1)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("user")
    for name, command in zip(("S.toml", "S2.toml"), COMMANDS):
        (folder / name).write_text(SCENARIO.format(**command))
    gains = io.recommended_gains()
    (folder / "G.json").write_text(io.gains_json(gains))
    return folder


@pytest.fixture(scope="module")
def readme_run(files):
    """The README's Python block, run exactly as printed, in the folder that holds S.toml and G.json."""
    import os

    code = _block("python", "## Python API")
    assert 'jaxauv.load_scenario("S.toml")' in code and "jaxauv.simulate(vehicle, gains, scenario)" in code
    cwd = os.getcwd()
    os.chdir(files)
    try:
        namespace = {}
        exec(compile(code, "README.md", "exec"), namespace)
    finally:
        os.chdir(cwd)
    return namespace


@pytest.fixture(scope="module")
def logs(files, tmp_path_factory):
    """``jaxauv simulate`` of both files: (out folders, captured 'wrote' line of the first)."""
    import contextlib
    import io as stdio

    outs = []
    for name in ("S.toml", "S2.toml"):
        out = tmp_path_factory.mktemp("run")
        text = stdio.StringIO()
        with contextlib.redirect_stdout(text):
            assert cli.main(["simulate", "--scenario", str(files / name), "--gains", str(files / "G.json"),
                             "--out", f"{out}/"]) == 0
        outs.append((out, text.getvalue()))
    return outs


# ------------------------------------------------------------------ A.1 the README and the seed

def test_readme_python_block_runs_as_printed(readme_run):
    traj, dloss = readme_run["traj"], readme_run["dloss"]
    assert traj.eta.shape == (200, 6) and np.all(np.isfinite(np.asarray(traj.eta)))  # S.toml's 20 s
    assert readme_run["scenario"].sensors is not None  # no [sensors] section: the chain is on
    leaves = [np.asarray(x) for x in jax.tree.leaves(dloss)]
    assert all(np.all(np.isfinite(x)) for x in leaves) and any(np.any(x != 0) for x in leaves)


def test_cli_and_api_give_the_same_trajectory(readme_run, logs, files):
    vehicle, scenario = jaxauv.load_scenario(files / "S.toml")
    assert int(scenario.sensors.seed) == 0
    api = io.trajectory_csv(jaxauv.simulate(vehicle, jaxauv.load_gains(files / "G.json"), scenario), scenario)
    assert (logs[0][0] / "trajectory.csv").read_text() == api  # row for row, digit for digit
    readme = io.trajectory_csv(readme_run["traj"], scenario)  # the README's own simulate of S.toml
    assert readme == api


# ------------------------------------------------------------------ A.2, C.8 identify on the project's own logs

def test_identify_recovers_another_sets_damping_from_simulate_logs_in_a_current(logs, tmp_path, capsys):
    paths = [str(out / "trajectory.csv") for out, _ in logs]
    header = open(paths[0]).read().splitlines()[:2]
    assert header == ["# current_mps = [-0.05, 0.0, 0.0]", "# sensors = true"]
    result = tmp_path / "c.json"
    assert cli.main(["identify", *sum((["--log", p] for p in paths), []), "--out", str(result)]) == 0
    assert "paste its keys" in capsys.readouterr().out
    fitted, truth = json.loads(result.read_text()), COEFFICIENT_SETS["ref16"]
    errors = {k: abs(-fitted[k] / truth[k] - 1.0) for k in DAMPING}
    assert max(errors.values()) < 0.05, errors  # started from the paper set: Y_vv 47.4 -> 0.899 (ref16)

    # the same logs with their header cut off: fitted in still water, the fit cannot explain them
    bare = []
    for i, p in enumerate(paths):
        bare.append(tmp_path / f"bare{i}.csv")
        bare[-1].write_text("\n".join(open(p).read().splitlines()[2:]) + "\n")
    refused = tmp_path / "refused.json"
    code = cli.main(["identify", "--log", str(bare[0]), "--log", str(bare[1]), "--out", str(refused)])
    captured = capsys.readouterr()
    assert code == cli.EXIT_POOR_FIT and not refused.exists() and "paste its keys" not in captured.out
    assert "does not explain the logs" in captured.err and "--current-mps" in captured.err
    # a current that contradicts the log's own record is bad input
    code = cli.main(["identify", "--log", paths[0], "--current-mps", "0", "0", "0", "--out", str(refused)])
    assert code == 2 and "records [-0.05, 0.0, 0.0] m/s" in capsys.readouterr().err


def test_log_times_jitter_gaps_and_bad_rows():
    n = 60
    rng = np.random.default_rng(0)
    t = np.arange(n) * 0.1 + rng.uniform(-0.01, 0.01, n)  # steps 20 % either side: a real logger's jitter
    t[40:] += 0.3  # a gap of 4 periods
    cols = {c: np.zeros(n) for c in io.REQUIRED_COLUMNS}
    cols["t_s"], cols["first_row"] = t, 4
    log = identify.log_data(cols, source="run.csv")
    np.testing.assert_allclose(log.tick_durations(), np.diff(t))  # fitted on the logged times
    assert identify.gaps(log).tolist() == [39]
    with jax.enable_x64(True):
        obs = identify._windows([log], jaxauv.paper_vehicle(), 1.5, 0.05, None, [np.zeros(3)])[0][0]
    assert obs.shape[0] == 6 and obs.shape[1] == 15  # 2 windows before the gap, 1 after, padded to 6
    back = t.copy()
    back[10] = back[9]
    with pytest.raises(ValueError, match=r"run.csv: row 14: t_s: time does not increase"):
        identify.log_data({**cols, "t_s": back}, source="run.csv")
    short = np.arange(n) * 0.1
    short[20:] -= 0.04  # a 0.06 s step, 40 % short
    with pytest.raises(ValueError, match=r"run.csv: row 24: t_s: a step of 0.06 s"):
        identify.log_data({**cols, "t_s": short}, source="run.csv")
    nan = cols["y_m"].copy()
    nan[7] = np.nan
    with pytest.raises(ValueError, match=r"run.csv: row 11: y_m: non-finite"):
        identify.log_data({**cols, "y_m": nan}, source="run.csv")


# ------------------------------------------------------------------ D.9 numbers and messages

def test_files_hold_the_digits_of_the_run(logs):
    out, wrote = logs[0]
    assert "//" not in wrote and f"wrote {out / 'trajectory.csv'}" in wrote
    rows = (out / "trajectory.csv").read_text().splitlines()[3:]
    assert [r.split(",")[0] for r in rows[:4]] + [rows[127].split(",")[0]] == ["0.0", "0.1", "0.2", "0.3", "12.7"]
    for field in ",".join(rows).split(","):
        assert field == str(np.float32(field)), field  # shortest text that reads back to the float32 value
    metrics = (out / "metrics.json").read_text()
    numbers = re.findall(r"-?\d+\.\d+(?:e-?\d+)?", metrics)
    assert numbers and all(n == str(np.float32(n)) for n in numbers), numbers
    doc = json.loads(metrics)
    assert set(doc["sway"]) == {"rise_time_s", "settling_time_s", "settling_band_pct", "overshoot_pct", "peak_m",
                                "peak_time_s", "steady_state_error_m"}
    assert {"peak_deg", "steady_state_error_deg"} <= set(doc["pitch"]) and "peak_mps" in doc["surge"]


def test_evaluate_prints_errors_to_four_significant_digits(logs, files, capsys):
    assert cli.main(["evaluate", "--scenario", str(files / "S.toml"), "--gains", str(files / "G.json")]) == 0
    lines = {ln.split()[0]: ln.split() for ln in capsys.readouterr().out.splitlines()[1:6]}
    doc = json.loads((logs[0][0] / "metrics.json").read_text())
    for axis in ("sway", "heave"):
        printed, value = float(lines[axis][-1]), doc[axis]["steady_state_error_m"]
        assert lines[axis][1] == "m" and printed == pytest.approx(value, rel=1e-3) and printed != 0.0


def test_gains_json_is_written_at_the_gains_precision():
    gains = jaxauv.Gains.from_dict({a: {"P": 0.1, "I": 13.2, "D": 9.99999971, "N": 10.0} for a in jaxauv.AXES})
    text = io.gains_json(gains)
    assert '"P": 0.1,' in text and '"I": 13.2,' in text and '"D": 10.0,' in text and "0000" not in text


def test_every_cli_option_has_help_and_fixed_choices_are_listed():
    import argparse

    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name, p in sub.choices.items():
        for action in p._actions:
            if action.option_strings and action.dest != "help":
                assert action.help, f"{name} {action.option_strings[0]}: no help"
    assert set(sub.choices["openloop"]._option_string_actions["--coefficients"].choices) == set(COEFFICIENT_SETS)


# ------------------------------------------------------------------ C.5-C.7 files mean what they say

def test_readme_tuning_example_merges_targets_per_axis_and_key(tmp_path):
    text = _block("toml", "### Tuning TOML")
    path = tmp_path / "T.toml"
    path.write_text(text)
    spec = io.load_tuning(path)
    (name, _, targets), = spec.cases
    overshoot, settling = np.asarray(targets.overshoot_pct), np.asarray(targets.settling_time_s)
    pitch, yaw = jaxauv.AXES.index("pitch"), jaxauv.AXES.index("yaw")
    # the file-level pitch targets hold in the case that only gives its own yaw overshoot
    assert overshoot[pitch] == pytest.approx(5.0) and settling[pitch] == pytest.approx(6.0)
    assert overshoot[yaw] == pytest.approx(10.0) and not np.isfinite(settling[yaw])
    # what the tuning report counts (tune.verify, hard logic, sensors on): the nominal plant, seed 0, the
    # recommended gains.  A member meets its targets only if pitch does too; with the yaw target alone
    # (the old replacing merge) this member "met its targets" while pitch never settled
    from jaxauv.tune import make_batch, verify

    report = verify(io.recommended_gains(), make_batch(spec.cases, spec.plants[:1], [0]))
    os_, ts = report.overshoot_pct[0], report.settling_time_s[0]
    expected = bool(os_[pitch] <= 5.0 and ts[pitch] <= 6.0 and os_[yaw] <= 10.0)  # NaN (never settles) fails
    assert bool(report.meets[0]) == expected
    assert not expected and not np.isfinite(ts[pitch])  # pitch does not settle in the 2 % band here


def _error(capsys, argv):
    code = cli.main(argv)
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    return code, err


def test_empty_files_are_refused(tmp_path, capsys):
    empty = tmp_path / "empty.toml"
    empty.write_text("# nothing yet\n")
    code, err = _error(capsys, ["evaluate", "--scenario", str(empty)])
    assert code == 2 and f"{empty}: no sections; to run the built-in scenario, leave out --scenario" in err
    code, err = _error(capsys, ["tune", "--scenario", str(empty), "--out", str(tmp_path / "g.json")])
    assert code == 2 and "no sections; a tuning file needs at least [tuning] tune" in err
    for text in ("", "{}"):
        gains = tmp_path / "g0.json"
        gains.write_text(text)
        code, err = _error(capsys, ["evaluate", "--gains", str(gains)])
        assert code == 2 and "to use the recommended gains, leave out --gains" in err
    assert not (tmp_path / "g.json").exists()


def test_options_name_their_choices(tmp_path, capsys):
    code, err = _error(capsys, ["tune", "--scenario", "T.toml", "--out", str(tmp_path / "g.json"), "--resume"])
    assert code == 2 and "--resume: needs --checkpoint" in err
    code, err = _error(capsys, ["evaluate", "--gains", "Paper"])
    assert code == 2 and "--gains Paper: no such file" in err and "recommended or paper" in err
    with pytest.raises(SystemExit) as exc:
        cli.main(["openloop", "--coefficients", "bogus"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "--coefficients: invalid choice: 'bogus'" in err and "strip_theory" in err


@pytest.mark.parametrize("section,line,fragment", [
    ("environment", "pipe_diameter_m = 40", "[environment] pipe_diameter_m: 40 m is implausible for a 1.15 m vehicle"),
    ("environment", "pipe_diameter_m = 3.0", "[environment] pipe_diameter_m: 3 m is wider than the sonars reach"),
    ("vehicle", "mass_kg = 2500000", "[vehicle] mass_kg: 2.5e+06 is implausible"),
    ("vehicle", "rho_kgpm3 = 1.2", "[vehicle] rho_kgpm3: 1.2 is implausible"),
    ("environment", "current_mps = [-50.0, 0.0, 0.0]", "[environment] current_mps: -50 is implausible"),
    ("simulation", "duration_s = 1e7", "[simulation] duration_s: 1e+07 is implausible"),
])
def test_implausible_values_and_derived_defaults_name_the_users_key(tmp_path, capsys, section, line, fragment):
    path = tmp_path / "s.toml"
    path.write_text(f"[{section}]\n{line}\n")
    code, err = _error(capsys, ["evaluate", "--scenario", str(path)])
    assert code == 2 and fragment in err and "sonar_max_range_m:" not in err


# ------------------------------------------------------------------ E.11 the TOML path is the Python path

def test_builtin_scenario_from_toml_equals_the_python_built_one_leaf_for_leaf():
    vehicle, scenario = jaxauv.load_scenario(cli._builtin_scenario_path())
    python = jaxauv.make_scenario([0.0, 0.1, -0.1, np.radians(10.0), np.radians(5.0)], current=[-0.05, 0.0, 0.0],
                                  duration=60.0, pipe_diameter=0.8, sensors=jaxauv.make_sensors())
    for built, ref in ((vehicle, jaxauv.paper_vehicle()), (scenario, python)):
        assert jax.tree.structure(built) == jax.tree.structure(ref)
        for a, b in zip(jax.tree.leaves(built), jax.tree.leaves(ref)):
            assert a.dtype == b.dtype and np.array_equal(np.asarray(a), np.asarray(b)), (a, b)
    assert float(np.asarray(scenario.sensors.sonars.mounts)[0, 2]) == float(np.float32(-0.05))
