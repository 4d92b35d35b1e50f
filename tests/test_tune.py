"""Gradient-based tuning: exact gradients (vs central differences in float64), the gain
parameterisation, the optimiser's NaN guard and checkpoint/resume, hard-logic verification."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxauv
from jaxauv import io
from jaxauv.metrics import step_info
from jaxauv.simulate import make_scenario, simulate
from jaxauv.tune import (NTS_MAX, GainMap, LossConfig, Targets, _lm_jacobian, aggregate,
                         batch_loss, case_loss, case_residuals, for_gradients, load_checkpoint, make_batch,
                         optimise, reference_response, verify)

PITCH5 = (0.0, 0.0, 0.0, math.radians(5.0), 0.0)
HAND = str(__import__("pathlib").Path(__file__).resolve().parents[1] / "experiments" / "gains" / "hand_tuned.json")


def _problem(dtype, duration=3.0, sensors=None):
    vehicle = jaxauv.paper_vehicle()
    scen = make_scenario(PITCH5, duration=duration, logic="smooth", sensors=sensors, pipe_diameter=0.8,
                         dtype=dtype)
    # tight targets so that every hinge is active and carries gradient
    targets = Targets.from_dict({"pitch": {"overshoot_pct": 0.5, "settling_time_s": 0.5, "rise_time_s": 0.5}},
                                dtype=dtype)
    return vehicle, scen, targets


def test_loss_gradient_matches_central_differences_for_gains_and_coefficients(x64):
    vehicle, scen, targets = _problem(jnp.float64)
    gmap = GainMap.for_axes(io.recommended_gains(), ["pitch", "yaw"], 0.1)
    gmap = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64) if eqx.is_inexact_array(x) else x, gmap)
    cfg = LossConfig(width=1e-2)

    def loss(theta, log_coeffs):
        # the pitch coefficients that shape this response: M_qq and the strip-theory M_qdot
        v = eqx.tree_at(lambda v: (v.hydro.M_qq, v.hydro.M_qdot), vehicle,
                        (-jnp.exp(log_coeffs[0]), -jnp.exp(log_coeffs[1])))
        batch = make_batch([("pitch", scen, targets)], [("paper", v)], [0])
        return batch_loss(theta, gmap, batch, cfg)[0]

    theta = gmap.theta0()
    c0 = jnp.log(jnp.abs(jnp.stack([vehicle.hydro.M_qq, vehicle.hydro.M_qdot]).astype(jnp.float64)))
    # one compile serves the gradient and every finite-difference evaluation (its value)
    value_and_grad = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
    f = lambda th, c: value_and_grad(th, c)[0]  # noqa: E731
    g_theta, g_c = value_and_grad(theta, c0)[1]
    assert float(f(theta, c0)) > 0.1  # the hinges are active

    def central(x, i, fn, h=1e-5):
        e = jnp.zeros_like(x).at[i].set(h)
        return (float(fn(x + e)) - float(fn(x - e))) / (2 * h)

    fd_theta = np.array([central(theta, i, lambda th: f(th, c0)) for i in range(theta.size)])
    fd_c = np.array([central(c0, i, lambda c: f(theta, c)) for i in range(c0.size)])
    for g, fd in ((np.asarray(g_theta), fd_theta), (np.asarray(g_c), fd_c)):
        assert np.linalg.norm(g - fd) / np.linalg.norm(fd) < 1e-4, (g, fd)
    # the check is not vacuous: the pitch gains and both coefficients move the loss
    assert np.linalg.norm(fd_theta[:4]) > 1e-3 and np.all(np.abs(np.asarray(g_c)) > 1e-4)

    # the forward-mode Jacobian LM uses, on the same problem: its residuals are the loss's
    # (sum of squares), 2 J^T r is the reverse-mode gradient just checked, and J v matches a
    # central difference of the residual vector along a random direction v
    batch = make_batch([("pitch", scen, targets)], [("paper", vehicle)], [0])
    r, J = _lm_jacobian(theta, gmap, batch, cfg)
    r, J = np.asarray(r), np.asarray(J)
    assert float(np.sum(r ** 2)) == pytest.approx(float(f(theta, c0)), rel=1e-10)
    np.testing.assert_allclose(2 * J.T @ r, np.asarray(g_theta), rtol=1e-8, atol=1e-12)
    v = jnp.asarray(np.random.default_rng(0).normal(size=theta.size))
    h = 1e-5
    # (the residuals at the shifted points from the same compiled call as J: one compile fewer)
    fd_r = (np.asarray(_lm_jacobian(theta + h * v, gmap, batch, cfg)[0])
            - np.asarray(_lm_jacobian(theta - h * v, gmap, batch, cfg)[0])) / (2 * h)
    assert np.linalg.norm(J @ np.asarray(v) - fd_r) / np.linalg.norm(fd_r) < 1e-4


def test_gain_map_round_trip_and_filter_range():
    base = io.recommended_gains()
    gmap = GainMap.for_axes(base, ["heave", "yaw"], 0.1)
    assert gmap.size == 8 and gmap.names()[:2] == ["heave.P", "heave.I"]
    g = gmap.gains(gmap.theta0())
    for k in "PDN":
        np.testing.assert_allclose(np.asarray(getattr(g, k)), np.asarray(getattr(base, k)), rtol=1e-5)
    # a free integral gain of 0 (heave) starts at the floor, fixed axes keep theirs exactly
    assert float(g.I[2]) == pytest.approx(1e-3, rel=1e-5) and float(g.I[0]) == float(base.I[0])
    n_index = [j for j, (g, _) in enumerate(gmap.free) if g == "N"]
    for extreme in (-1e3, 1e3):
        n_ts = np.asarray(gmap.gains(gmap.theta0().at[jnp.asarray(n_index)].set(extreme)).N) * 0.1
        assert np.all(n_ts <= NTS_MAX + 1e-6) and np.all(n_ts > 0)
    with pytest.raises(ValueError, match="unknown axis"):
        GainMap.for_axes(base, ["roll"], 0.1)


def test_aggregates():
    x = jnp.arange(10.0)
    assert float(aggregate(x, LossConfig(aggregate="mean"))) == 4.5
    assert float(aggregate(x, LossConfig(aggregate="max"))) == 9.0
    assert float(aggregate(x, LossConfig(aggregate="cvar", cvar_alpha=0.2))) == 8.5  # mean of the worst 2


def test_reference_response_has_the_overshoot_and_settling_it_is_built_from():
    t = jnp.arange(0.0, 40.0, 1e-3)
    for os_, ts, band in ((5.0, 6.0, 2.0), (10.0, 7.0, 5.0), (1.0, 20.0, 2.0)):
        y = reference_response(t, os_, ts, band)
        s = step_info(t, y, 0.0, 1.0, settling_threshold=band / 100)
        assert float(s.overshoot) == pytest.approx(os_, abs=2e-3)
        # the band is reached by the decay envelope at ts: the response itself is inside it no later
        assert 0.5 * ts <= float(s.settling_time) <= ts + 1e-3


def test_residual_blocks_against_their_definitions():
    vehicle = jaxauv.paper_vehicle()
    scen = make_scenario(PITCH5, duration=4.0, pipe_diameter=0.8)
    traj = simulate(vehicle, io.load_gains(HAND), scen)
    targets = Targets.from_dict({"pitch": {"overshoot_pct": 5.0, "settling_time_s": 3.0}})
    cfg = LossConfig(pump_weight=2.0, effort_weight=0.5, hold_weight=0.3, tracking_weight=1.5,
                     envelope_weight=7.0)
    qmax = float(vehicle.pumps.max_flow)
    r, _ = case_residuals(traj, targets, cfg, qmax)
    r = np.asarray(r, np.float64)
    n = traj.t.shape[0]
    assert r.shape == (15 + 5 * n + 10 * n + 5 * n + 7 * (n - 1) + 1,)
    assert float(case_loss(traj, targets, cfg, qmax)[0]) == pytest.approx(float(np.sum(r ** 2)), rel=1e-5)
    first = r[15:15 + 5 * n].reshape(n, 5)
    t = np.asarray(traj.t, np.float64)
    # hold block of an axis not stepped: sqrt(w / n) error / scale (heave: 5 mm)
    z_err = np.asarray(traj.eta[:, 2] - traj.setpoint[:, 2], np.float64)
    np.testing.assert_allclose(first[:, 2], np.sqrt(0.3 / n) * z_err / 0.005, rtol=1e-4, atol=1e-7)
    # tracking block of the stepped axis: response / step minus the reference from 0.85 x the targets
    z = np.asarray(traj.eta[:, 4], np.float64) / math.radians(5.0)
    ref = np.asarray(reference_response(jnp.asarray(t), 0.85 * 5.0, 0.85 * 3.0, 0.85 * 2.0))
    np.testing.assert_allclose(first[:, 3], np.sqrt(1.5 / n) * (z - ref), atol=2e-6)
    # overshoot envelope: the hand-tuned gains overshoot 9 %, above 0.85 x 5 %
    env_os = r[15 + 5 * n:15 + 15 * n].reshape(n, 10)[:, 3]
    np.testing.assert_allclose(env_os, np.sqrt(7.0 / n) * np.maximum(z - 1.0425, 0.0), atol=2e-6)
    assert np.max(env_os) > 0
    # pump block: the flow change per period while holding (after the 3 s settle target)
    pumps = r[15 + 20 * n:15 + 20 * n + 7 * (n - 1)].reshape(n - 1, 7)
    hold = t[1:] >= 3.0 - 1e-9
    dq = np.diff(np.asarray(traj.pump_flows, np.float64), axis=0) / qmax
    np.testing.assert_allclose(pumps, np.where(hold[:, None], dq, 0.0) * np.sqrt(2.0 / (7 * hold.sum())),
                               rtol=1e-4, atol=1e-7)
    assert np.any(pumps != 0)


def test_verify_measures_settling_in_each_members_band_and_pump_activity():
    from jaxauv.evaluate import pump_activity_pct, run_metrics

    vehicle = jaxauv.paper_vehicle()
    gains = io.load_gains(HAND)
    hard = make_scenario(PITCH5, duration=8.0, pipe_diameter=0.8)
    t2 = Targets.from_dict({"pitch": {"settling_time_s": 7.0}})
    t5 = Targets.from_dict({"pitch": {"settling_time_s": 7.0, "settling_band_pct": 5.0}})
    rep = verify(gains, make_batch([("2", hard, t2), ("5", hard, t5)], [("paper", vehicle)], [0]))
    traj = simulate(vehicle, gains, hard)
    for i, band in enumerate((0.02, 0.05)):
        s = step_info(traj.t, traj.eta[:, 4], 0.0, math.radians(5.0), settling_threshold=band)
        np.testing.assert_allclose(rep.settling_time_s[i, 3], float(s.settling_time), rtol=1e-5)
        assert rep.settling_band_pct[i, 3] == 100 * band
    # the hand-tuned pitch does not settle in 2 % within 8 s, but does in 5 %: one misses, one meets
    assert np.isnan(rep.settling_time_s[0, 3]) and list(rep.meets) == [False, True]
    assert rep.excess() == pytest.approx(1.0)  # never settled counts as settling at twice its target
    m = run_metrics(traj, band_pct=5.0, max_flow=float(vehicle.pumps.max_flow))
    assert m["pitch"]["settling_band_pct"] == 5.0
    assert m["pitch"]["settling_time_s"] == pytest.approx(float(rep.settling_time_s[1, 3]), rel=1e-5)
    q = np.asarray(traj.pump_flows, np.float64)
    last = np.asarray(traj.t)[1:] >= float(traj.t[-1]) - 20.0 + 1e-9  # the whole 8 s run
    expect = 100 * np.sqrt(np.mean((np.diff(q, axis=0)[last] / float(vehicle.pumps.max_flow)) ** 2, axis=0))
    np.testing.assert_allclose(m["pump_activity_pct"], expect, rtol=1e-9)
    np.testing.assert_allclose(rep.pump_activity_pct[0], expect, rtol=1e-4)
    assert pump_activity_pct(traj, 1.0, window_s=0.25)[0] >= 0 and max(expect) > 0.1


def _toy(theta):
    # minimum at 3, but the loss is undefined (NaN) beyond 1.5 in the first coordinate
    loss = jnp.sum((theta - 3.0) ** 2)
    return jnp.where(theta[0] > 1.5, jnp.nan, loss), None


def test_nan_guard_rejects_bad_steps_and_never_keeps_them():
    vg = jax.value_and_grad(_toy, has_aux=True)
    final, history, _ = optimise(vg, jnp.zeros(2), steps=60, learning_rate=0.5)
    rejected = [h for h in history if not h["accepted"]]
    assert rejected, "the optimiser should have stepped into the NaN region"
    assert all(np.isfinite(_toy(jnp.asarray(h["theta"]))[0]) for h in history)
    assert history[-1]["learning_rate"] < 0.5 * 0.5 ** (len(rejected) - 1) + 1e-12
    assert np.isfinite(final).all() and final[0] <= 1.5
    assert float(_toy(jnp.asarray(final))[0]) <= 0.25 * float(_toy(jnp.zeros(2))[0]) + 1e-3  # it still made progress


def test_checkpoint_resume_continues_the_same_run(tmp_path):
    vg = jax.value_and_grad(lambda th: (jnp.sum((th - jnp.arange(3.0)) ** 2 * jnp.arange(1.0, 4.0)), None),
                            has_aux=True)
    straight, h_straight, _ = optimise(vg, jnp.zeros(3), steps=12, learning_rate=0.1)
    ck = str(tmp_path / "ck.npz")
    optimise(vg, jnp.zeros(3), steps=7, learning_rate=0.1, checkpoint=ck, checkpoint_every=7)
    step = load_checkpoint(ck, jnp.zeros(3), _adam_state_like())[2]
    assert step == 6  # the state before the 7th step, whose result had not been evaluated
    resumed, h_resumed, _ = optimise(vg, jnp.zeros(3), steps=12, learning_rate=0.1, checkpoint=ck, resume=True)
    assert len(h_resumed) == 12
    np.testing.assert_allclose(resumed, straight, rtol=1e-6)
    np.testing.assert_allclose([h["loss"] for h in h_resumed], [h["loss"] for h in h_straight], rtol=1e-6)
    with pytest.raises(ValueError, match="different tuning problem"):
        optimise(vg, jnp.zeros(4), steps=12, checkpoint=ck, resume=True)


def _adam_state_like():
    from jaxauv.tune import adam_with_clipping

    return adam_with_clipping(0.1).init(jnp.zeros(3))


def _pitch_check_cases():
    """An 8 s pitch step with a target it meets and one it cannot (settle in 0.5 s)."""
    hard = make_scenario(PITCH5, duration=8.0, pipe_diameter=0.8)
    ok = Targets.from_dict({"pitch": {"overshoot_pct": 50.0, "settling_time_s": 7.9}})
    return hard, ok, Targets.from_dict({"pitch": {"settling_time_s": 0.5}})


def test_verify_uses_hard_logic_and_step_info():
    vehicle = jaxauv.paper_vehicle()
    gains = io.recommended_gains()
    hard, ok, too_tight = _pitch_check_cases()
    batch = make_batch([("ok", hard, ok), ("tight", hard, too_tight)], [("paper", vehicle)], [0])
    rep = verify(gains, batch)
    s = step_info(*(lambda tr: (tr.t, tr.eta[:, 4], 0.0, math.radians(5.0)))(simulate(vehicle, gains, hard)))
    assert rep.settling_time_s[0, 3] == pytest.approx(float(s.settling_time), rel=1e-5)
    assert rep.overshoot_pct[0, 3] == pytest.approx(float(s.overshoot), rel=1e-4, abs=1e-4)
    assert np.isnan(rep.overshoot_pct[0, :3]).all()  # axes without a step
    assert list(rep.meets) == [True, False]
    # the tuners' check skips the wall contact far from the wall: the same report to the bit
    fast = verify(gains, batch, skip_far=True)
    for k in ("overshoot_pct", "settling_time_s", "rise_time_s", "min_clearance_m", "meets", "pump_activity_pct"):
        np.testing.assert_array_equal(getattr(fast, k), getattr(rep, k))
    # the differentiated rollout is the smooth one without sensor rounding
    assert for_gradients(hard).logic == "smooth" and hard.logic == "hard"


TUNE_TOML = """
[environment]
pipe_diameter_m = 0.8
[sensors]
enabled = false
[simulation]
duration_s = 2.0
[setpoint]
pitch_deg = 5.0
[targets.pitch]
overshoot_pct = 5.0
settling_time_s = 1.0
[tuning]
tune = ["pitch"]
steps = 3
check_every = 2
"""


# 8 s of a 5 deg pitch step, perfect sensing: the hand-tuned gains overshoot 9.2 % and do not settle
# in the 2 % band within the run; the recommended ones meet these targets (1.2 %, 4.8 s)
TUNE8_TOML = (TUNE_TOML.replace("duration_s = 2.0", "duration_s = 8.0")
              .replace("settling_time_s = 1.0", "settling_time_s = 6.0"))


def test_cli_tune_writes_gains_figures_and_report(tmp_path, capsys):
    from jaxauv.cli import main

    path = tmp_path / "t.toml"
    path.write_text(TUNE8_TOML.replace("steps = 3", "steps = 6\nstop_at_target = true"))
    out, plots = tmp_path / "gains.json", tmp_path / "plots"
    from jaxauv.tune import loss_trace_count

    traces = loss_trace_count()
    assert main(["tune", "--scenario", str(path), "--out", str(out), "--plots", str(plots), "--gains", HAND]) == 0
    assert loss_trace_count() - traces <= 2  # residuals+Jacobian and trial residuals: once each, not per step
    tuned = io.load_gains(str(out))
    base = io.load_gains(HAND)
    np.testing.assert_array_equal(np.asarray(tuned.P)[:3], np.asarray(base.P)[:3])  # only pitch was free
    import json

    report = json.loads((plots / "tuning.json").read_text())
    assert report["method"] == "lm"  # the default
    assert report["free_gains"] == ["pitch.P", "pitch.I", "pitch.D", "pitch.N"]
    after, before = report["after"][0], report["before"][0]
    assert after["axis"] == "pitch" and after["plant"] == "paper"  # named as the file names the set
    assert after["overshoot_target_pct"] == 5.0 and after["settling_target_s"] == 6.0
    assert after["settling_band_pct"] == 2.0
    assert before["settling_time_s"] is None and before["overshoot_pct"] > 9.0 and not before["meets"]
    # LM meets both targets within its few steps, and says when
    assert after["meets"] and after["overshoot_pct"] <= 5.0 and after["settling_time_s"] <= 6.0
    assert report["improved"] and float(tuned.P[3]) != float(base.P[3])
    assert report["reached"] is not None and report["reached"]["step"] <= 6
    out_text = capsys.readouterr().out
    assert "after:" in out_text and "<= 5]" in out_text and "2 % band" in out_text


def test_cli_tune_never_writes_worse_gains(tmp_path, capsys):
    # the start meets loose targets; Adam with a reckless learning rate wrecks the response, and the
    # tuner must write the starting gains unchanged and say so
    from jaxauv.cli import main

    path = tmp_path / "t.toml"
    path.write_text(TUNE8_TOML.replace("settling_time_s = 6.0", "settling_time_s = 6.0\nsettling_band_pct = 3.0")
                    .replace("steps = 3", "steps = 4\nlearning_rate = 5.0")
                    .replace("check_every = 2", "check_every = 1"))
    out = tmp_path / "gains.json"
    assert main(["tune", "--scenario", str(path), "--out", str(out), "--method", "adam"]) == 0
    text = capsys.readouterr().out
    assert "before: 1/1" in text and "writing the starting gains unchanged" in text
    assert "3 % band" in text and "after: 1/1" in text
    tuned, base = io.load_gains(str(out)), io.recommended_gains()
    for k in "PIDN":
        np.testing.assert_array_equal(np.asarray(getattr(tuned, k)), np.asarray(getattr(base, k)))


@pytest.mark.parametrize("edit, key", [
    ('tune = ["pitch"]', 'tune = ["roll"]'),
    ("steps = 3", "steps = 0"),
    ("settling_time_s = 1.0", "settling_time_s = -1.0"),
    ("[tuning]", "[tuning]\nwobble = 1"),
    ("[targets.pitch]", "[targets.rol]"),
    ("settling_time_s = 1.0", "settling_time_s = 1.0\nsettling_band_pct = 100.0"),
    ("steps = 3", "steps = 3\nmethod = \"newton\""),
])
def test_cli_tune_bad_input_exits_2_and_writes_nothing(tmp_path, capsys, edit, key):
    from jaxauv.cli import main

    path = tmp_path / "t.toml"
    path.write_text(TUNE_TOML.replace(*(edit, key)))
    out = tmp_path / "gains.json"
    assert main(["tune", "--scenario", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("jaxauv: error: ") and str(path) in err and "\n" not in err
    assert not out.exists()


def test_imu_reset_average_shrinks_the_offset():
    from jaxauv.imu import IMU, imu_init

    keys = jax.random.split(jax.random.key(3), 4000)
    for n in (1, 16):
        imu = IMU(attitude_noise=0.01, reset_samples=n)
        ref = jax.vmap(lambda k: imu_init(imu, jnp.zeros(3), k).reference)(keys)
        assert float(jnp.std(ref)) == pytest.approx(0.01 / np.sqrt(n), rel=0.05)
    with pytest.raises(ValueError, match="reset_samples"):
        IMU(reset_samples=0)


def test_truncated_backpropagation_keeps_values_and_cuts_gradients():
    from jaxauv.simulate import rollout

    vehicle = jaxauv.paper_vehicle()
    scen = make_scenario(PITCH5, duration=1.2, logic="smooth", pipe_diameter=0.8)
    base = io.recommended_gains()

    def pitch_sum(p, window):
        g = eqx.tree_at(lambda g: g.P, base, p)
        return jnp.sum(rollout(vehicle, g, scen, gradient_window=window).eta[:, 4])

    # (the rematerialised tick, checkpoint_ticks, is the tuning loss's default: its gradient is checked
    # against central differences in test_loss_gradient_matches_central_differences_for_gains_and_coefficients)
    full = jax.jit(jax.value_and_grad(lambda p: pitch_sum(p, None)))(base.P)
    cut = jax.jit(jax.value_and_grad(lambda p: pitch_sum(p, 4)))(base.P)
    assert float(cut[0]) == float(full[0])  # forward values unchanged
    assert np.linalg.norm(np.asarray(full[1])) > 0
    assert np.all(np.isfinite(np.asarray(cut[1])))
    # later windows no longer see how the gains moved the state at their start: a smaller sensitivity
    assert 0 < abs(float(cut[1][3])) < abs(float(full[1][3]))


def test_bang_bang_time_from_the_plant_vector_field(x64):
    from jaxauv.dynamics import PlantInput, PlantState, vector_field
    from jaxauv.evaluate import bang_bang_time
    from jaxauv.jets import ROWS

    vehicle = jaxauv.paper_vehicle()
    qmax = float(vehicle.pumps.max_flow)
    table = np.asarray(vehicle.switching_table)

    def accel(row, dof):
        # the plant's own angular acceleration at rest with the row's pumps full on (no pump lag)
        flows = jnp.asarray(qmax * table[ROWS.index(row)])
        d = vector_field(vehicle, PlantState(eta=jnp.zeros(6), nu=jnp.zeros(6), flows=flows),
                         PlantInput(flow_command=flows, current=jnp.zeros(3)))
        return abs(float(d.nu[dof]))

    step = math.radians(5.0)
    for axis, letter, dof in (("pitch", "M", 4), ("yaw", "N", 5)):
        a1, a2 = accel("+" + letter, dof), accel("-" + letter, dof)
        expected = math.sqrt(2 * step * (1 / a1 + 1 / a2))  # accelerate at a1, brake at a2
        assert bang_bang_time(vehicle, axis, step) == pytest.approx(expected, rel=1e-9)
    # time grows as the square root of the step
    assert bang_bang_time(vehicle, "sway", 0.4) == pytest.approx(2 * bang_bang_time(vehicle, "sway", 0.1), rel=1e-12)


@pytest.mark.parametrize("band", ["0", "100", "nan"])
def test_cli_evaluate_bad_band_exits_2(band, capsys):
    from jaxauv.cli import main

    assert main(["evaluate", "--band-pct", band]) == 2
    err = capsys.readouterr().err
    assert err.startswith("jaxauv: error: --band-pct") and err.count("\n") == 1


def test_wall_skip_over_members_and_population_keeps_the_loss():
    """The loss's rollouts skip the wall contact where no member (and no population member) is near it:
    the CMA-ES population loss, reduced over both vmap axes, equals the loss of each gain set computed
    with the contact in every period (the skipped smooth force is < 1e-15 N)."""
    import dataclasses

    from jaxauv.tune import _population_loss, batch_loss, problem_from_spec
    root = __import__("pathlib").Path(__file__).resolve().parents[1]
    full = io.load_tuning(str(root / "experiments" / "scenarios" / "table10.toml"))
    spec = full._replace(plants=full.plants[:1], seeds=(0,), horizon_ticks=20)
    gmap, train, _ = problem_from_spec(spec._replace(axes=("pitch", "yaw")), io.load_gains(HAND))
    th = gmap.theta0()
    thetas = jnp.stack([th, th + 0.3, th - 0.3])
    skipped = np.asarray(_population_loss(thetas, gmap, train, spec.loss))
    every = dataclasses.replace(spec.loss, skip_far=False)
    full_contact = np.asarray(jax.jit(jax.vmap(lambda t: batch_loss(t, gmap, train, every)[0]))(thetas))
    np.testing.assert_allclose(skipped, full_contact, rtol=1e-6)
    assert np.ptp(full_contact) > 1e-3 * np.max(full_contact)  # the three gain sets really differ


def test_batches_concatenate_the_parts_and_lm_reaches_a_stationary_point_of_their_sum():
    """Two parts pulling pitch P and D apart (other targets): the concatenated residual is the parts'
    (each times sqrt(weight)), the scalar loss is its sum of squares, and LM over both ends where the
    weighted sum's gradient vanishes, though part a's alone does not."""
    from jaxauv.lm import LMOptions, levenberg_marquardt
    from jaxauv.tune import Batches, _lm_residuals
    vehicle = jaxauv.paper_vehicle()
    scen = for_gradients(make_scenario(PITCH5, duration=6.0, pipe_diameter=0.8))
    fast = Targets.from_dict({"pitch": {"overshoot_pct": 1.0, "settling_time_s": 4.0}})
    slow = Targets.from_dict({"pitch": {"overshoot_pct": 8.0, "settling_time_s": 6.0}})
    # parts of the same shapes share one compiled rollout; a part may have its own LossConfig
    a = make_batch([("a", scen, fast)], [("paper", vehicle)], [0])
    b = make_batch([("b", scen, slow)], [("paper", vehicle)], [0])
    cfg = LossConfig()
    both = Batches(parts=(a, b), weights=(1.0, 4.0))
    gmap = GainMap(base=io.load_gains(HAND), period=jnp.asarray(0.1, jnp.float32), free=(("P", 3), ("D", 3)))
    th = gmap.theta0()

    def rj(x):  # one compiled program (the Jacobian's) serves every call below: compiles dominate here
        r, j = _lm_jacobian(jnp.asarray(x, jnp.float32), gmap, both, cfg)
        return np.asarray(r, np.float64), np.asarray(j, np.float64)
    r, j0 = rj(th)
    ra, rb = (np.asarray(_lm_residuals(th, gmap, x, cfg), np.float64) for x in (a, b))
    np.testing.assert_allclose(r, np.concatenate([ra, 2.0 * rb]), rtol=1e-5, atol=1e-9)
    assert both.size == 2 and [lab[0] for lab in both.labels] == ["a", "b"]
    loss, (members, _) = eqx.filter_jit(batch_loss)(th, gmap, both, cfg)
    assert float(loss) == pytest.approx(float(np.sum(r ** 2)), rel=1e-5)
    assert float(loss) == pytest.approx(float(members[0] + 4.0 * members[1]), rel=1e-6)
    with pytest.raises(ValueError, match="weights"):
        Batches(parts=(a, b), weights=(1.0,))
    with pytest.raises(ValueError, match="finite"):
        Batches(parts=(a, b), weights=(1.0, -1.0))
    assert Batches(parts=(a, b), configs=(None, LossConfig(effort_weight=1.0))).config(1, cfg).effort_weight == 1.0

    out = levenberg_marquardt(rj, lambda x: rj(x)[0], np.asarray(th, np.float64), max_iterations=30,
                              options=LMOptions(ftol=1e-10, gtol=1e-12, broyden=False))
    # true Jacobians every step: this checks the batches' sum, not Broyden's convergence (tests/test_lm.py)
    r1, j1 = rj(out.x)
    n_a = ra.size  # the first rows are part a's
    c0, g0 = np.sum(r ** 2), j0.T @ r
    c1, g1, g1a = np.sum(r1 ** 2), j1.T @ r1, j1[:n_a].T @ r1[:n_a]
    assert c1 < 0.9 * c0
    assert np.linalg.norm(g1) < 1e-2 * np.linalg.norm(g0)
    assert np.linalg.norm(g1a) > 10 * np.linalg.norm(g1)  # part a alone would move on


def test_verify_over_batches_is_the_parts_reports_one_after_the_other():
    from jaxauv.tune import Batches
    vehicle = jaxauv.paper_vehicle()
    gains = io.recommended_gains()
    hard, ok, tight = _pitch_check_cases()
    p1 = make_batch([("ok", hard, ok), ("tight", hard, tight)], [("paper", vehicle)], [0])
    p2 = make_batch([("tight", hard, tight), ("ok", hard, ok)], [("paper", vehicle)], [0])
    r1, r2 = verify(gains, p1), verify(gains, p2)
    both = verify(gains, Batches(parts=(p1, p2)))
    assert list(both.meets) == list(r1.meets) + list(r2.meets) == [True, False, False, True]
    np.testing.assert_array_equal(both.settling_time_s, np.concatenate([r1.settling_time_s, r2.settling_time_s]))
    np.testing.assert_array_equal(both.pump_activity_pct, np.concatenate([r1.pump_activity_pct, r2.pump_activity_pct]))
    from jaxauv.tune import HardReport
    for k in HardReport._fields:  # every field joined with its own name's, none by position
        if k not in ("labels", "targets"):
            np.testing.assert_array_equal(getattr(both, k), np.concatenate([getattr(r1, k), getattr(r2, k)]), err_msg=k)
    assert both.labels == r1.labels + r2.labels
    np.testing.assert_array_equal(both.targets.settling_time_s[:, 3], np.float32([7.9, 0.5, 0.5, 7.9]))
    assert both.score() == (2, -(r1.excess() + r2.excess()))


def test_targets_scripts_put_the_command_filter_on_every_scenario():
    """experiments/tune_targets.py's ``--command-filter`` (shared by tune_all.py and quiet_pumps.py):
    one or five time constants, refused outside 0-60 s or malformed, and set on every case's scenario
    and the file's own, in the scenario's dtype; None leaves the file as it is."""
    import argparse
    import importlib.util
    import pathlib

    root = pathlib.Path(__file__).resolve().parents[1]
    spec_ = importlib.util.spec_from_file_location("tune_targets", root / "experiments" / "tune_targets.py")
    tt = importlib.util.module_from_spec(spec_)
    spec_.loader.exec_module(tt)
    assert tt.command_filter_arg("0.3") == 0.3
    assert tt.command_filter_arg("1,0.5,0.5,0.3,0.3") == (1.0, 0.5, 0.5, 0.3, 0.3)
    for bad in ("-0.1", "61", "nan", "0.3,0.3", "fast"):
        with pytest.raises(argparse.ArgumentTypeError, match="one or five time constants"):
            tt.command_filter_arg(bad)
    plain = tt.load("table4_robust.toml")
    assert plain.scenario.command_filter is None and all(s.command_filter is None for _, s, _ in plain.cases)
    taus = (1.0, 0.5, 0.5, 0.3, 0.2)
    spec = tt.load("table4_robust.toml", taus)
    assert len(spec.cases) == len(plain.cases) == 2
    for scen in [spec.scenario, *(s for _, s, _ in spec.cases)]:
        assert scen.command_filter.dtype == scen.dt.dtype
        np.testing.assert_array_equal(np.asarray(scen.command_filter), np.asarray(taus, np.float32))
    # nothing else moved: the setpoints and the sensors are the file's
    np.testing.assert_array_equal(np.asarray(spec.cases[0][1].setpoint), np.asarray(plain.cases[0][1].setpoint))
    assert spec.cases[1][1].sensors is not None and spec.cases[1][1].logic == plain.cases[1][1].logic
    one = tt.load("table10.toml", 0.25)
    assert np.all(np.asarray(one.cases[0][1].command_filter) == np.float32(0.25))


def test_quiet_pumps_search_finds_a_known_minimum_and_holds_n_ts():
    """experiments/quiet_pumps.py's coordinate search on an analytic score (no rollouts): yaw P
    halved and the yaw low-pass at 0.3 s are found from the start (1, 0.2) to a few %, the
    coordinates the score ignores stay put, and a score that rewards a larger pitch N stops at
    N Ts = 1.8."""
    import importlib.util
    import pathlib

    root = pathlib.Path(__file__).resolve().parents[1]
    spec_ = importlib.util.spec_from_file_location("quiet_pumps", root / "experiments" / "quiet_pumps.py")
    qp = importlib.util.module_from_spec(spec_)
    spec_.loader.exec_module(qp)
    base = io.recommended_gains()
    p0, n0 = float(base.P[4]), float(base.N[3])

    def score(g, taus):
        v = (math.log(float(g.P[4]) / (0.5 * p0))) ** 2 + (math.log(taus[4] / 0.3)) ** 2 - 1e-3 * float(g.N[3])
        return v, {}
    g, taus, value, history = qp.search(base, (1.0, 0.2, 0.2, 0.2, 0.2), score, sweeps=14, progress=lambda _: None)
    assert abs(float(g.P[4]) / (0.5 * p0) - 1) < 0.05 and abs(taus[4] / 0.3 - 1) < 0.05
    assert float(g.N[3]) == pytest.approx(18.0, rel=1e-6) and n0 < 18.0  # N Ts = 1.8 at Ts = 0.1 s
    assert taus[0] == 1.0 and taus[1] == taus[2] == 0.2  # surge is not searched; lateral untouched
    np.testing.assert_allclose(np.asarray(g.D), np.asarray(base.D), rtol=1e-6)
    assert value < history[0]["score"]


_SPLIT_SCRIPT = r"""
import json
import jax, jax.numpy as jnp, numpy as np
from jaxauv import tune
from jaxauv.tune import _SPLIT, LossConfig, _lm_jacobian, _population_loss, _split_over_devices
assert jax.device_count() == 2, jax.devices()
# the split's own arithmetic (padding, order, the reshapes back) on stand-ins for the rollout's residuals
# and population loss, so the two-device programs are small to compile; what a device computes on its share
# is the one-device program itself
w = jnp.arange(1.0, 6.0)
tune.batch_residuals = lambda th, gmap, batch, cfg: jnp.concatenate(
    [jnp.sin(th) * w, th[:3] ** 2, jnp.sum(th)[None] ** 3])
tune._population = lambda thetas, gmap, batch, cfg: jnp.sum(jnp.cos(thetas) * w, axis=-1) + thetas[:, 0] ** 3
th = jnp.array([0.3, -0.2, 0.5, 0.1, -0.4])  # 5 tangents over 2 devices: 3 + 2, one padded
one, two = LossConfig(), LossConfig(host_devices=2)
r1, j1 = _lm_jacobian(th, None, None, one)
r2, j2 = _lm_jacobian(th, None, None, two)
direct = jax.jacfwd(lambda t: tune.batch_residuals(t, None, None, None))(th)
thetas = jnp.stack([th, th + 0.3, th - 0.3])  # 3 over 2 devices: one padded row
p1, p2 = _population_loss(thetas, None, None, one), _population_loss(thetas, None, None, two)
where = jax.jit(lambda rows: _split_over_devices(
    lambda part: jnp.full(part.shape[:1], jax.lax.axis_index(_SPLIT)), rows, (), 2))(jnp.zeros((5, 1)))
print(json.dumps({"r": [np.asarray(r1).tolist(), np.asarray(r2).tolist()],
                  "j": [np.asarray(j1).tolist(), np.asarray(j2).tolist(), np.asarray(direct).tolist()],
                  "p": [np.asarray(p1).tolist(), np.asarray(p2).tolist(),
                        np.asarray(tune._population(thetas, None, None, None)).tolist()],
                  "where": np.asarray(where).ravel().tolist()}))
"""


def test_jacobian_and_population_split_over_two_host_devices_keep_their_values():
    """``LossConfig.host_devices = 2`` computes the Jacobian's tangents and the CMA-ES population in
    halves on two XLA CPU devices: the same residuals, Jacobian and population losses as one
    device and as jax.jacfwd, an odd count of tangents and of candidates (padded) included; each device
    gets its own rows, in order."""
    import json
    import os
    import subprocess
    import sys
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="host_devices"):
            LossConfig(host_devices=bad)
    root = __import__("pathlib").Path(__file__).resolve().parents[1]
    env = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") +
                                      " --xla_force_host_platform_device_count=2").strip(),
               PYTHONPATH=str(root) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = subprocess.run([sys.executable, "-c", _SPLIT_SCRIPT], env=env, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["where"] == [0, 0, 0, 1, 1, 1]  # the rows in order, 3 per device, the last padded
    r1, r2 = (np.asarray(x) for x in got["r"])
    j1, j2, direct = (np.asarray(x) for x in got["j"])
    assert j1.shape == (r1.size, 5) == (9, 5)
    np.testing.assert_allclose(j1, direct, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(r2, r1, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(j2, j1, rtol=1e-6, atol=1e-7)
    p1, p2, p_direct = (np.asarray(x) for x in got["p"])
    assert p1.shape == (3,) and np.ptp(p1) > 1e-3
    np.testing.assert_allclose(p1, p_direct, rtol=1e-6)
    np.testing.assert_allclose(p2, p1, rtol=1e-6)


def test_inexact_jacobians_for_lm_against_the_exact_one():
    """``LossConfig.jacobian_shared_seeds``: members that differ only in their seed share one Jacobian,
    computed on the first seed of each (case, plant): on members that are equal it is the exact Jacobian,
    and a member whose arrays differ is not grouped.  ``jacobian_substeps``: the Jacobian's rollouts at a
    coarser RK4 step (the period kept) stay close to the exact rollouts, and a step beyond the pump lag's
    RK4 limit is refused.  The residuals are always every member's own.  (The coarse Jacobian's own
    program is not compiled here, to save a minute: the race in experiments/tune_compare.py runs it.)"""
    import dataclasses

    from jaxauv.tune import Batch, Batches, _lm_residuals, _plan_batch, jacobian_plan
    vehicle = jaxauv.paper_vehicle()

    def open_water(s):  # no wall: a smaller program to compile three times (the contact is not what is tested)
        return for_gradients(dataclasses.replace(s, pipe=dataclasses.replace(s.pipe, wall=None)))
    scen = open_water(make_scenario(PITCH5, duration=2.0))
    yaw = open_water(make_scenario((0.0, 0.0, 0.0, 0.0, math.radians(5.0)), duration=2.0))
    tp = Targets.from_dict({"pitch": {"overshoot_pct": 1.0, "settling_time_s": 1.0}})
    ty = Targets.from_dict({"yaw": {"overshoot_pct": 1.0, "settling_time_s": 1.0}})
    two = make_batch([("p", scen, tp), ("y", yaw, ty)], [("paper", vehicle)], [0])
    idx = np.array([0, 0, 1, 1])  # each case twice, as two noise seeds of a sensors-on batch would be
    take = lambda x: x[idx]  # noqa: E731
    batch = Batch(vehicles=jax.tree.map(take, two.vehicles), scenarios=jax.tree.map(take, two.scenarios),
                  keys=None, targets=jax.tree.map(take, two.targets),
                  labels=(("p", "paper", 0), ("p", "paper", 1), ("y", "paper", 0), ("y", "paper", 1)))
    gmap = GainMap(base=io.load_gains(HAND), period=jnp.asarray(0.1, jnp.float32),
                   free=(("P", 3), ("P", 4)))
    th = gmap.theta0()
    cfg = LossConfig()
    shared = dataclasses.replace(cfg, jacobian_shared_seeds=True)
    coarse = dataclasses.replace(shared, jacobian_substeps=5)
    assert jacobian_plan(batch, cfg) is None
    assert jacobian_plan(batch, shared) == ((0, 2), (0, 0, 1, 1), 10)
    assert jacobian_plan(Batches(parts=(batch, two)), coarse) == (((0, 2), (0, 0, 1, 1), 5), ((0, 1), (0, 1), 5))
    # the same label but other targets: not the same member up to its seed, so not grouped
    other = dataclasses.replace(batch, targets=jax.tree.map(lambda x: x.at[1].multiply(2.0), batch.targets))
    assert jacobian_plan(other, shared)[:2] == ((0, 1, 2), (0, 1, 2, 2))
    sub = _plan_batch(batch, jacobian_plan(batch, coarse))
    assert sub.scenarios.substeps == 5 and sub.labels == (batch.labels[0], batch.labels[2])
    np.testing.assert_allclose(np.asarray(sub.scenarios.dt), 0.02, rtol=1e-6)
    fast_pumps = dataclasses.replace(batch, vehicles=eqx.tree_at(
        lambda v: v.pumps.time_constant, batch.vehicles, jnp.full(4, 0.005, jnp.float32)))
    with pytest.raises(ValueError, match="jacobian_substeps = 5.*stability"):
        jacobian_plan(fast_pumps, coarse)
    with pytest.raises(ValueError, match="unroll_substeps"):
        LossConfig(unroll_substeps=0)
    # jaxauv tune's LM default: one RK4 step per 0.1 s period where the 0.2 s pump lag allows it, the
    # fewest stable ones for a 5 ms lag (0.1 / (2.78 x 0.005) = 7.2 -> 8), the file's own when no fewer are
    from jaxauv.tune import lm_default_config
    assert lm_default_config(cfg, batch).jacobian_substeps == 1
    assert lm_default_config(cfg, Batches(parts=(batch, fast_pumps))).jacobian_substeps == 8
    one = dataclasses.replace(batch, scenarios=dataclasses.replace(batch.scenarios, substeps=1))
    assert lm_default_config(cfg, one) is cfg

    # two Jacobian compiles (each a minute on the 2 cores): the exact one and the shared one
    r0, j0 = (np.asarray(x, np.float64) for x in _lm_jacobian(th, gmap, batch, cfg))
    r1, j1 = (np.asarray(x, np.float64) for x in _lm_jacobian(th, gmap, batch, shared))
    assert j0.shape == j1.shape == (r0.size, 2)
    np.testing.assert_allclose(r1, r0, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(j1, j0, rtol=1e-5, atol=1e-7 * np.max(np.abs(j0)))
    rows = j1.reshape(4, -1, 2)
    np.testing.assert_array_equal(rows[1], rows[0])  # member 1's rows are member 0's copy
    half = j0.shape[0] // 2  # the pitch case's rows: pitch's P acts, yaw's hardly
    assert np.max(np.abs(j0[:half, 0])) > 10 * np.max(np.abs(j0[:half, 1]))
    # the coarse plan's rollouts (5 RK4 steps of 0.02 s per period) against the exact members' residuals
    # (scaled as a batch of 2, not 4): close, not equal
    rc = np.asarray(_lm_residuals(th, gmap, sub, cfg), np.float64).reshape(2, -1) * math.sqrt(2.0)
    fine = r0.reshape(4, -1)[[0, 2]] * 2.0
    err = np.max(np.abs(rc - fine)) / np.max(np.abs(fine))
    assert 0 < err < 1e-4
