"""Identification of Table II coefficients (and jet geometry) from logged trajectories.

Synthetic logs: the closed loop (perfect sensing, recommended gains) on a vehicle whose seven
coefficients are the `paper` set scaled by 0.75-1.35, three 40 s runs that each excite some
axes (sway steps, heave steps, pitch and yaw steps, surge steps in all three), written through
``io.trajectory_csv`` with white noise on every logged state: 2 mm on positions, 0.1 deg on
angles, 2 mm/s on velocities, 0.1 deg/s on rates.  The fits start from the `paper` set.  All the
fits below share one compiled window Jacobian (same window length and chunk shape).
"""

import json

import equinox as eqx
import jax
import numpy as np
import pytest

import jaxauv
from jaxauv import cli, identify, io
from jaxauv.vehicle import COEFFICIENT_SETS, TABLE_II_NAMES

SCALE = dict(X_udot=1.3, Y_vdot=0.8, X_uu=1.25, Y_vv=0.75, Z_ww=1.35, M_qq=0.8, N_rr=1.2)
TRUE = {k: -COEFFICIENT_SETS["paper"][k] * s for k, s in SCALE.items()}  # SNAME signs
TRUE_GEOMETRY = dict(zip(identify.GEOMETRY_KEYS, (1.935e-5, 1.368e-5, 0.3105)))  # paper_jets()
NOISE = np.array([0.002] * 3 + [np.radians(0.1)] * 3 + [0.002] * 3 + [np.radians(0.1)] * 3)  # SI, CHANNELS order
DURATION, HOLD = 40.0, 10.0
# A pipe wide enough that no log touches its wall: the pitch/yaw log drifts 0.34 m sideways, and a contact
# ends fit windows (identify models the water only), which would leave fewer than the 12 windows counted below.
PIPE = 2.0
D10 = np.radians(10.0)
# (axes stepped with their amplitude, surge setpoints in turn): one log each
RUNS = (({1: 0.3}, (0.15, 0.0)), ({2: 0.3}, (0.05, 0.2)), ({3: D10, 4: D10}, (0.1, 0.0)))


def _schedule(steps, surge):
    ticks = int(round(DURATION / 0.1))
    sp = np.zeros((ticks, 5))
    for k in range(int(DURATION / HOLD)):
        rows = slice(int(k * HOLD / 0.1), int((k + 1) * HOLD / 0.1))
        sp[rows, 0] = surge[k % len(surge)]
        for axis, amp in steps.items():
            sp[rows, axis] = amp * (1 if k % 2 == 0 else -1)
    return sp


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """Paths of the three noisy trajectory.csv files."""
    folder = tmp_path_factory.mktemp("logs")
    rng = np.random.default_rng(7)
    paths = []
    with jax.enable_x64(True):
        truth = jaxauv.make_vehicle(hydro=jaxauv.coefficients("paper", **TRUE))
        for i, (steps, surge) in enumerate(RUNS):
            scenario = jaxauv.make_scenario(_schedule(steps, surge), duration=DURATION, pipe_diameter=PIPE)
            traj = jaxauv.simulate(truth, jaxauv.recommended_gains(), scenario)
            noisy = rng.normal(size=(traj.t.shape[0], 12)) * NOISE
            traj = eqx.tree_at(lambda t: (t.eta, t.nu), traj, (traj.eta + noisy[:, :6], traj.nu + noisy[:, 6:]))
            path = folder / f"run{i}.csv"
            path.write_text(io.trajectory_csv(traj))
            paths.append(str(path))
    return paths


def _fit(paths, **kwargs):
    with jax.enable_x64(True):
        return identify.fit_coefficients([io.read_trajectory_csv(p) for p in paths], jaxauv.paper_vehicle("paper"),
                                         sources=paths, **kwargs)


@pytest.fixture(scope="module")
def fitted(logs):
    return _fit(logs)


@pytest.fixture(scope="module")
def fitted_geometry(logs):
    return _fit(logs, geometry=True)


def _errors(values, truth):
    return {k: values[k] / truth[k] - 1.0 for k in truth}


def test_recovers_every_coefficient_within_5_percent(fitted):
    values, info = fitted
    err = _errors(values, TRUE)
    # measured: X_udot +0.41 %, Y_vdot +0.06 %, X_uu -0.12 %, Y_vv -0.64 %, Z_ww -0.41 %, M_qq +0.68 %, N_rr -1.19 %
    # (relative standard errors 0.19-1.16 %)
    assert max(abs(e) for e in err.values()) < 0.05, err
    assert set(values) == set(TABLE_II_NAMES) and all(v < 0 for v in values.values())
    # the start was far off (cost falls by orders of magnitude) and the fit ends at the noise level
    assert info["cost_history"][-1] < 0.05 * info["cost_history"][0]
    assert 0.9 < info["rms_scaled_residual"] < 1.05
    # its own error bars cover the error and are small: every coefficient is identifiable from these logs
    for k in TABLE_II_NAMES:
        assert info["relative_std_error"][k] < 0.015, (k, info["relative_std_error"][k])
        assert abs(err[k]) < 4 * info["relative_std_error"][k], (k, err[k], info["relative_std_error"][k])
    # the noise levels it estimated from second differences are the ones planted
    for levels in info["noise"]:
        planted = np.concatenate([NOISE[:3], np.degrees(NOISE[3:6]), NOISE[6:9], np.degrees(NOISE[9:])])
        np.testing.assert_allclose(list(levels.values()), planted, rtol=0.2)
    assert info["windows"] == 12 and info["window_s"] == pytest.approx(10.0)


def test_geometry_too_and_what_is_identifiable(fitted_geometry):
    """With A_1, A_7, L_J free as well, the surge group has a near-symmetry.

    Surge obeys (m - X_udot) u' = rho Q7^2 / A_7 - rho Q7 u + X_uu u|u|: scaling m - X_udot,
    X_uu and 1/A_7 together changes only the small intake-drag term, so X_udot, X_uu and A_7
    are strongly correlated (0.97-0.99) with standard errors of 2-6 %, while their combinations
    A_7 (m - X_udot) (full-thrust acceleration) and X_uu / (m - X_udot) are sharp.  Everything
    else is found as well as with the geometry known.
    """
    values, info = fitted_geometry
    truth = {**TRUE, **TRUE_GEOMETRY}
    err = _errors(values, truth)
    assert set(values) == set(TABLE_II_NAMES) | set(identify.GEOMETRY_KEYS)
    # measured: Y_vdot +0.11 %, Y_vv -1.07 %, Z_ww -1.31 %, M_qq +0.45 %, N_rr -1.35 %, A_1 +0.48 %, L_J +0.39 %
    for k in ("Y_vdot", "Y_vv", "Z_ww", "M_qq", "N_rr", "A_1_m2", "L_J_m"):
        assert abs(err[k]) < 0.05, (k, err[k])
    # measured: X_udot +1.53 % (s.e. 6.0 %), X_uu +0.69 % (2.5 %), A_7 -0.51 % (2.0 %); combinations +0.01 %, +0.16 %
    m_x = lambda v: 2.5 - v["X_udot"]  # noqa: E731
    assert values["A_7_m2"] * m_x(values) / (truth["A_7_m2"] * m_x(truth)) - 1 == pytest.approx(0, abs=0.01)
    assert (values["X_uu"] / m_x(values)) / (truth["X_uu"] / m_x(truth)) - 1 == pytest.approx(0, abs=0.02)
    keys = info["fitted"]
    corr = np.asarray(info["correlation"])
    assert abs(corr[keys.index("X_udot"), keys.index("A_7_m2")]) > 0.9  # the diagnostics flag it
    assert info["relative_std_error"]["X_udot"] > 3 * info["relative_std_error"]["Y_vdot"]
    assert "strongly correlated" in identify.format_report(values, info)


def test_output_pastes_into_a_scenario_vehicle_section(tmp_path, fitted_geometry):
    values, _ = fitted_geometry
    text = json.dumps(values)  # JSON-ready as returned
    lines = "\n".join(f"{k} = {v!r}" for k, v in json.loads(text).items())
    path = tmp_path / "s.toml"
    path.write_text(f'[vehicle]\ncoefficients = "ref18"\n{lines}\n')
    with jax.enable_x64(True):
        loaded, _ = io.load_scenario(str(path))
        expected = identify.apply_coefficients(jaxauv.paper_vehicle("paper"), values)
    for k in TABLE_II_NAMES:
        assert float(getattr(loaded.hydro, k)) == values[k] == float(getattr(expected.hydro, k))
    assert float(loaded.jets.area[0]) == pytest.approx(values["A_1_m2"], rel=1e-15)
    assert float(loaded.jets.area[6]) == pytest.approx(values["A_7_m2"], rel=1e-15)
    assert float(loaded.jets.lever) == pytest.approx(values["L_J_m"], rel=1e-15)


def test_rolled_rk4_is_rk4(x64):
    """The fit replays the plant with RK4's stages in a scan (half the compile time): the same step."""
    from jaxauv.integrator import rk4_step, rk4_step_rolled

    def f(x):  # a non-linear field on a pytree, like the plant state
        return {"a": -x["a"] * x["b"], "b": jax.numpy.sin(x["a"]) - 0.3 * x["b"] ** 2}

    x = {"a": jax.numpy.array([0.7, -1.2]), "b": jax.numpy.array([0.4, 2.0])}
    for a, b in zip(jax.tree.leaves(rk4_step_rolled(f, x, 0.1)), jax.tree.leaves(rk4_step(f, x, 0.1))):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-15)


def test_pump_lag_inversion_replays_the_logged_flows(x64):
    vehicle = jaxauv.paper_vehicle()
    qmax = float(vehicle.pumps.max_flow)
    rng = np.random.default_rng(0)
    command = rng.uniform(0, qmax, size=(20, 7))
    a = np.exp(-0.1 / float(vehicle.pumps.time_constant))
    flows = [np.zeros(7)]
    for c in command:  # exact first-order lag over a 0.1 s tick
        flows.append(c + (flows[-1] - c) * a)
    np.testing.assert_allclose(identify.commanded_flows(np.array(flows), vehicle, 0.1, dt=0.0005), command,
                               rtol=0, atol=1e-12 * qmax)


def test_bad_logs_name_the_column():
    t = np.arange(50) * 0.1
    cols = {c: np.zeros(50) for c in io.CSV_COLUMNS[:20]}
    cols["t_s"] = t
    with pytest.raises(ValueError, match="run.csv: Q3_lps: missing column"):
        identify.log_data({k: v for k, v in cols.items() if k != "Q3_lps"}, source="run.csv")
    with pytest.raises(ValueError, match="run.csv: sample 1: t_s: a step of 0.0794328 s, shorter than the 25 %"):
        identify.log_data({**cols, "t_s": t ** 1.1}, source="run.csv")
    with pytest.raises(ValueError, match="run.csv: sample 0: Q1_lps: negative pump flow"):
        identify.log_data({**cols, "Q1_lps": -np.ones(50)}, source="run.csv")
    with pytest.raises(ValueError, match="X_uv: not a Table II coefficient"):
        identify.fit_coefficients([cols], jaxauv.paper_vehicle(), names=("X_uv",))


def test_cli_identify_writes_the_coefficients(tmp_path, logs, capsys):
    out = tmp_path / "coefficients.json"
    code = cli.main(["identify", "--log", logs[0], "--out", str(out), "--coefficients", "paper",
                     "--current-mps", "0", "0", "0"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    values = json.loads(out.read_text())
    assert set(values) == set(TABLE_II_NAMES) and all(np.isfinite(v) and v < 0 for v in values.values())
    # one sway-and-surge log: sway and surge coefficients are found; heave and pitch are not excited,
    # so the prior holds them near the start (Z_ww, M_qq moved by ~3 %) and the report says so
    assert values["Y_vdot"] == pytest.approx(TRUE["Y_vdot"], rel=0.05)
    assert values["X_uu"] == pytest.approx(TRUE["X_uu"], rel=0.05)
    assert values["Z_ww"] == pytest.approx(-55.7, rel=0.1) and values["M_qq"] == pytest.approx(-2.426, rel=0.1)
    assert "not determined by these logs" in captured.out and "Z_ww, M_qq" in captured.out
    assert f"wrote {out}" in captured.out


def _cli_error(tmp_path, capsys, argv):
    out = tmp_path / "c.json"
    code = cli.main(["identify", *argv, "--out", str(out)])
    err = capsys.readouterr().err
    assert not out.exists() and not list(tmp_path.glob("c.json*"))  # nothing written, not even a temp file
    return code, err


@pytest.mark.parametrize("content,fragment", [
    (None, "file not found"),
    ("t_s,x_m\n0.0,abc\n", "row 2: x_m: not a number: 'abc'"),
    (",".join(c for c in io.CSV_COLUMNS if c != "Q7_lps") + "\n" + ",".join(["0"] * (len(io.CSV_COLUMNS) - 1)) + "\n",
     "Q7_lps: missing column"),
])
def test_cli_identify_bad_log_exits_2(tmp_path, capsys, content, fragment):
    path = tmp_path / "run.csv"
    if content is not None:
        path.write_text(content)
    code, err = _cli_error(tmp_path, capsys, ["--log", str(path)])
    assert code == 2 and err.startswith("jaxauv: error: ") and err.count("\n") == 1
    assert str(path) in err and fragment in err and "Traceback" not in err


def test_cli_identify_short_log_and_bad_options_exit_2(tmp_path, capsys, logs):
    short = tmp_path / "short.csv"
    short.write_text("\n".join(open(logs[0]).read().splitlines()[:31]) + "\n")  # 3 s, shorter than a window
    code, err = _cli_error(tmp_path, capsys, ["--log", str(short)])
    assert code == 2 and f"{short}: t_s: 30 samples, shorter than one window" in err and err.count("\n") == 1
    with pytest.raises(SystemExit) as exc:  # argparse's choices: the option and every set it takes
        cli.main(["identify", "--log", logs[0], "--coefficients", "ref99", "--out", str(tmp_path / "c.json")])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "--coefficients: invalid choice: 'ref99'" in err and "ref16" in err


def test_cli_identify_non_finite_result_exits_3(tmp_path, capsys, logs, monkeypatch):
    monkeypatch.setattr(identify, "fit_coefficients", lambda *a, **k: ({"X_uu": float("nan")}, {}))
    code, err = _cli_error(tmp_path, capsys, ["--log", logs[0]])
    assert code == 3 and "non-finite" in err


def test_fit_jet_geometry_recovers_planted_geometry(x64):
    """Table V fit: open-loop velocities of a planted (A_1, A_7, L_J) are fitted back from another start."""
    vehicle = jaxauv.paper_vehicle()
    planted = (2.6e-5, 1.1e-5, 0.42)  # m^2, m^2, m: away from the fit's default start (2.0e-5, 1.4e-5, 0.3)
    kw = dict(duration=12.0, dt=0.05)  # shorter and coarser than Table V's 40 s: the same map, cheaper
    targets = identify.openloop_velocities(identify.with_geometry(vehicle, *planted), **kw)
    params, history = identify.fit_jet_geometry(vehicle, targets, iterations=12, **kw)
    got = [params[k] for k in identify.GEOMETRY_KEYS]
    np.testing.assert_allclose(got, planted, rtol=1e-6)
    assert history[-1][1] < 1e-12 < history[0][1]


def test_wall_contact_ticks_end_fit_windows(x64):
    """A tick where the pipe wall pushed the hull is not hydrodynamics: no fit window spans it."""
    n, period = 61, 0.1
    states = np.zeros((n, 12))
    states[:, 6] = 0.01 * np.arange(n)  # any smooth surge, the windows' content does not matter here
    cols = {name: states[:, i] for i, name in enumerate(identify.CHANNELS)}
    cols.update({f"Q{i}_lps": np.zeros(n) for i in range(1, 8)})
    cols["t_s"] = period * np.arange(n)
    force = np.zeros(n)
    force[25] = 1.5  # the wall pushed during tick 25 -> 26
    vehicle = jaxauv.paper_vehicle()
    free = identify.log_data(cols, source="free.csv")
    touched = identify.log_data({**cols, "wall_force_n": force}, source="touched.csv")
    assert identify.wall_ticks(free).size == 0 and identify.wall_ticks(touched).tolist() == [25]

    def windows(lg):
        data, _, steps = identify._windows([lg], vehicle, 1.0, 0.05, np.ones(12), [np.zeros(3)])
        return int(np.sum(np.asarray(data[4]))), steps

    # 61 samples in windows of 10: 6 without the contact; with it, 0..25 holds 2 and 26..60 holds 3
    assert windows(free) == (6, 10)
    assert windows(touched) == (5, 10)
