"""controller_step: one pure function, float32 and float64, finite outputs, traced once."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxauv
from jaxauv.controller import controller_init, controller_step, make_controller
from jaxauv.io import recommended_gains


def _ctrl(vehicle, **kw):
    return make_controller(vehicle, recommended_gains(), **kw)


def test_float32_and_float64_agree():
    sp = jnp.array([0.0, 0.1, -0.1, 0.17, 0.09])
    meas = jnp.array([0.01, 0.02, -0.01, 0.05, 0.0])
    out = {}
    for x64 in (False, True):
        with jax.enable_x64(x64):
            v = jaxauv.paper_vehicle()
            p = _ctrl(v)
            s = controller_init(p)
            for _ in range(5):
                s, q = controller_step(p, s, sp.astype(v.mass.dtype), meas.astype(v.mass.dtype))
            assert q.dtype == (jnp.float64 if x64 else jnp.float32)
            out[x64] = np.asarray(q, np.float64)
    np.testing.assert_allclose(out[False], out[True], rtol=1e-5, atol=1e-11)


def test_command_filter_is_a_first_order_lag_and_tau_zero_is_no_filter(vehicle32):
    """P-only axes on a constant error: the command follows u (1 - (1 - a)^(k+1)), a = Ts / (tau + Ts),
    the flows come from the filtered command, and tau = 0 gives the unfiltered controller to the bit."""
    z = jnp.zeros(5)
    gains = jaxauv.Gains(P=jnp.array([0.5, 2.0, -1.0, 4.0, 3.0]), I=z, D=z, N=jnp.full(5, 5.0))
    taus = jnp.array([0.0, 0.1, 0.3, 1.0, 2.5])
    sp = jnp.array([0.1, 0.05, 0.2, 0.1, -0.1])
    meas = jnp.zeros(5)
    filt = make_controller(vehicle32, gains, command_filter=taus)
    zero = make_controller(vehicle32, gains, command_filter=0.0)
    none = make_controller(vehicle32, gains)
    u = np.clip(np.asarray(gains.P) * np.asarray(sp), -1, 1)
    a = 0.1 / (np.asarray(taus, np.float64) + 0.1)
    # a P = 1 controller fed the filtered command as its error: the flows the mixer makes of that command
    probe = make_controller(vehicle32, jaxauv.Gains(P=jnp.ones(5), I=z, D=z, N=jnp.full(5, 5.0)))
    sf, s0, sn = controller_init(filt), controller_init(zero), controller_init(none)
    for k in range(30):
        sf, qf = controller_step(filt, sf, sp, meas)
        s0, q0 = controller_step(zero, s0, sp, meas)
        sn, qn = controller_step(none, sn, sp, meas)
        np.testing.assert_allclose(np.asarray(sf.command), u * (1 - (1 - a) ** (k + 1)), rtol=2e-5, atol=1e-7)
        assert np.array_equal(np.asarray(q0), np.asarray(qn))
        assert np.array_equal(np.asarray(s0.command), np.asarray(sn.command))
        _, q_probe = controller_step(probe, controller_init(probe), sf.command, meas)
        assert np.array_equal(np.asarray(qf), np.asarray(q_probe))
    # a bad sample on one axis holds that axis's filter state (its last command)
    held, _ = controller_step(filt, sf, sp, meas.at[1].set(jnp.nan))
    assert float(held.command[1]) == float(sf.command[1]) and float(held.command[2]) != float(sf.command[2])
    with pytest.raises(ValueError, match="command_filter_s"):
        make_controller(vehicle32, gains, command_filter=-0.1)


def test_nonfinite_measurement_never_reaches_the_pumps(vehicle32):
    p = _ctrl(vehicle32)
    s = controller_init(p)
    sp = jnp.array([0.0, 0.1, -0.1, 0.17, 0.09])
    s, q0 = controller_step(p, s, sp, jnp.zeros(5))
    bad = jnp.array([jnp.nan, 0.01, jnp.inf, 0.0, 0.0])
    s_before = s
    s, q = controller_step(p, s, sp, bad)
    assert np.all(np.isfinite(np.asarray(q)))
    assert np.all(np.isfinite(np.asarray(s.pid.integrator)))
    assert int(s.faults) == 1
    # the bad axes hold their states and last command; the good ones move on
    for i in (0, 2):
        assert float(s.pid.integrator[i]) == float(s_before.pid.integrator[i])
        assert float(s.pid.filter[i]) == float(s_before.pid.filter[i])
        assert float(s.command[i]) == float(s_before.command[i])
    assert float(s.pid.filter[1]) != float(s_before.pid.filter[1]) or float(s.pid.integrator[1]) != float(
        s_before.pid.integrator[1])
    s, q = controller_step(p, s, sp, jnp.zeros(5))
    assert int(s.faults) == 1


def test_flows_stay_inside_pump_limits(vehicle32):
    p = _ctrl(vehicle32, mixer="clip")
    rng = np.random.default_rng(3)
    step = jax.jit(controller_step)
    s = controller_init(p)
    for _ in range(50):
        s, q = step(p, s, jnp.asarray(rng.normal(size=5), jnp.float32), jnp.asarray(rng.normal(size=5), jnp.float32))
        q = np.asarray(q)
        assert np.all(q >= 0) and np.all(q <= float(vehicle32.pumps.max_flow) * (1 + 1e-6))


def test_yaw_error_and_derivative_wrap(vehicle32):
    p = _ctrl(vehicle32)
    meas = jnp.array([0, 0, 0, 0, -np.pi + 0.05])
    s = controller_init(p, meas)  # bumpless: the derivative filter starts at this heading
    s1, _ = controller_step(p, s, jnp.array([0, 0, 0, 0, np.pi - 0.05]), meas)
    # true error is -0.1 rad (the short way round), so the yaw command is negative
    assert float(s1.command[4]) < 0
    # crossing the +-pi seam is a 0.02 rad move, not a 2 pi one: no derivative kick
    g = jaxauv.Gains(P=jnp.ones(5), I=jnp.zeros(5), D=jnp.ones(5), N=jnp.full(5, 10.0))
    p = make_controller(vehicle32, g)
    sp = jnp.array([0, 0, 0, 0, np.pi])
    s = controller_init(p, jnp.array([0, 0, 0, 0, np.pi - 0.01]))
    s, _ = controller_step(p, s, sp, jnp.array([0, 0, 0, 0, np.pi - 0.01]))
    s, _ = controller_step(p, s, sp, jnp.array([0, 0, 0, 0, -np.pi + 0.01]))
    # |P e| + |D N diff| <= 0.01 + 10 * 0.02 = 0.21; a 2 pi kick would saturate at 1
    assert abs(float(s.command[4])) < 0.25


def test_controller_step_traces_once(vehicle32):
    traces = []

    @jax.jit
    def step(p, s, sp, m):
        traces.append(1)
        return controller_step(p, s, sp, m)

    p = _ctrl(vehicle32)
    s = controller_init(p)
    for k in range(5):
        p2 = jax.tree.map(lambda x: x * (1 + 0.1 * k) if jnp.issubdtype(x.dtype, jnp.floating) else x, p)
        s, _ = step(p2, s, jnp.full(5, 0.1 * k, jnp.float32), jnp.zeros(5, jnp.float32))
    assert len(traces) == 1


def test_derivative_from_rate_inputs_and_refusals(vehicle32):
    from jaxauv.controller import compile_controller, rate_axes

    assert rate_axes(True) == (False, True, True, True, True)
    assert rate_axes(["yaw"]) == (False, False, False, False, True)
    with pytest.raises(ValueError, match="surge"):
        _ctrl(vehicle32, derivative_from_rate=["surge"])
    with pytest.raises(ValueError, match="derivative_on_measurement"):
        _ctrl(vehicle32, derivative_from_rate=True, derivative_on_measurement=False)
    p = _ctrl(vehicle32, derivative_from_rate=["pitch", "yaw"])
    s0 = controller_init(p, jnp.array([0.0, 0.0, 0.0, 0.1, 0.2]))
    np.testing.assert_array_equal(np.asarray(s0.pid.filter), [0.0, 0.0, 0.0, 0.0, 0.0])  # bumpless: rates at 0
    sp = jnp.array([0.0, 0.1, -0.1, 0.17, 0.09])
    meas = jnp.array([0.01, 0.02, -0.01, 0.05, 0.0])
    with pytest.raises(ValueError, match="no rate"):
        controller_step(p, s0, sp, meas)
    nan = jnp.float32(jnp.nan)
    rate = jnp.array([nan, nan, nan, 0.01, -0.02])  # the unused entries may be NaN
    s1, q = controller_step(p, s0, sp, meas, rate)
    assert int(s1.faults) == 0 and np.all(np.isfinite(np.asarray(q)))
    # a bad rate on a rate axis holds that axis only, and counts a fault
    s2, q2 = controller_step(p, s0, sp, meas, rate.at[4].set(nan))
    assert int(s2.faults) == 1 and np.all(np.isfinite(np.asarray(q2)))
    np.testing.assert_array_equal(np.asarray(s2.pid.filter)[4], np.asarray(s0.pid.filter)[4])
    np.testing.assert_array_equal(np.asarray(s2.command)[:4], np.asarray(s1.command)[:4])
    # the compiled host-loop step is the same function
    step = compile_controller(p, s0)
    s3, q3 = step(s0, sp, meas, rate)
    s4, q4 = jax.jit(lambda s, r: controller_step(p, s, sp, meas, r))(s0, rate)
    np.testing.assert_array_equal(np.asarray(q3), np.asarray(q4))
    np.testing.assert_array_equal(np.asarray(s3.pid.filter), np.asarray(s4.pid.filter))
    with pytest.raises(ValueError, match="no rate"):
        step(s0, sp, meas)


# ----------------------------------------------------------------------------- hold mode


def _hold_gains():
    z = jnp.zeros(5)
    return jaxauv.Gains(P=jnp.array([0.5, 2.0, 3.0, 4.0, 5.0]), I=z, D=z, N=jnp.full(5, 5.0))


def test_hold_mode_enters_after_exactly_the_dwell_and_leaves_past_the_release_band():
    """hold_step on a scripted error: the count of consecutive samples inside the band reaches
    round(dwell / Ts) = 4 and the mode switches on that sample; an error between the bands neither
    enters nor leaves (hysteresis); the first one past the release band leaves; error_tau filters."""
    from jaxauv.controller import HoldState, hold_step, make_hold

    h = make_hold(band=0.1, release=0.3, dwell_s=0.4, command_filter=0.5, gain_scale=0.5)
    z = jnp.zeros(5)
    st = HoldState(error=z, count=z, mode=jnp.zeros(5, bool))
    #          inside x3, between (resets the count), inside x4 (enters on the 4th), between x2 (stays), past
    errors = [0.05] * 3 + [0.2] + [0.05] * 4 + [0.25, -0.29] + [0.31] + [0.05] * 3
    expect = [0] * 3 + [0] + [0, 0, 0, 1] + [1, 1] + [0] + [0] * 3
    modes = []
    for e in errors:
        st, mode = hold_step(h, st, jnp.full(5, e), 0.1)
        modes.append(int(mode[0]))
        assert np.array_equal(np.asarray(mode), np.asarray(st.mode))
    assert modes == expect
    # a filtered error: b = Ts / (tau_e + Ts) = 0.5 at tau_e = Ts; a one-sample spike of 0.5 reads 0.25 (stays),
    # held twice it reads 0.375 (leaves)
    hf = make_hold(band=0.1, release=0.3, dwell_s=0.1, error_filter=0.1)
    st = HoldState(error=z, count=z, mode=jnp.zeros(5, bool))
    st, m = hold_step(hf, st, z, 0.1)
    assert bool(m[0])
    st, m = hold_step(hf, st, jnp.full(5, 0.5), 0.1)
    np.testing.assert_allclose(np.asarray(st.error), 0.25)
    assert bool(m[0])
    st, m = hold_step(hf, st, jnp.full(5, 0.5), 0.1)
    assert not bool(m[0])


def test_hold_mode_splits_p_scales_d_and_lags_the_command(vehicle32):
    """P and D axes (I = 0), a constant error e inside the band, the mode's error filter b = 0.5: before hold
    c = P e; from the sample the mode switches (dwell 3 samples) the P path reads s e + (1 - s) e_f with
    e_f = e (1 - (1 - b)^(k+1)), the D path is s times its own, and the command follows the hold lag
    a = Ts / (tau_h + Ts), so it moves by a times the PID output's change (no jump); an error past the
    release band leaves hold on its first sample with the full gains and no lag."""
    from jaxauv.controller import make_hold

    z = jnp.zeros(5)
    gains = jaxauv.Gains(P=jnp.array([0.5, 2.0, 3.0, 4.0, 5.0]), I=z, D=jnp.full(5, 0.2), N=jnp.full(5, 5.0))
    s_h, tau_h, b = 0.4, 0.3, 0.5
    hold = make_hold(band=0.2, release=0.25, dwell_s=0.3, command_filter=tau_h, gain_scale=s_h, error_filter=0.1)
    p = make_controller(vehicle32, gains, hold=hold, derivative_on_measurement=False)
    st = controller_init(p)
    e, meas = 0.05, jnp.zeros(5)
    P, D, N = (np.asarray(x, np.float64) for x in (gains.P, gains.D, gains.N))
    a = 0.1 / (tau_h + 0.1)
    c, xf = np.zeros(5), np.zeros(5)
    for k in range(8):
        st, _ = controller_step(p, st, jnp.full(5, e), meas)
        ef = e * (1 - (1 - b) ** (k + 1))
        d = D * N * (e - xf)  # the derivative on the error: filter x_f += N Ts (e - x_f)
        xf = xf + N * 0.1 * (e - xf)
        if k < 2:
            u = P * e + d
            new = u
        else:
            u = P * (s_h * e + (1 - s_h) * ef) + s_h * d
            new = a * u + (1 - a) * c
        np.testing.assert_allclose(np.asarray(st.hold.error), ef, rtol=1e-6)
        np.testing.assert_allclose(np.asarray(st.command), new, rtol=2e-5, atol=1e-7)
        if k == 2:  # the switch: the command moves by a times the PID output's change, not by the change
            np.testing.assert_allclose(np.asarray(st.command) - c, a * (u - c), rtol=2e-5, atol=1e-7)
        assert np.all(np.asarray(st.hold.mode) == (k >= 2))
        c = new
    # past the release band: e_f = e_f + b (0.6 - e_f) > 0.25 at once, the unscheduled law, no lag
    st, _ = controller_step(p, st, jnp.full(5, 0.6), meas)
    assert not np.any(np.asarray(st.hold.mode))
    np.testing.assert_allclose(np.asarray(st.command), np.clip(P * 0.6 + D * N * (0.6 - xf), -1, 1), rtol=1e-5)


def test_hold_mode_off_is_the_controller_before_and_bad_samples_hold_the_mode(vehicle32):
    """hold None: no hold state in the pytree (the default controller's arithmetic, the golden vectors);
    a hold that never enters (band 0) gives the unscheduled flows; a non-finite error holds that axis's
    mode state; bad values are refused naming the key."""
    from jaxauv.controller import make_hold

    g = recommended_gains()
    plain = make_controller(vehicle32, g)
    assert plain.hold is None and controller_init(plain).hold is None
    never = make_controller(vehicle32, g, hold=make_hold(band=0.0, release=0.0, dwell_s=0.1))
    sp = jnp.array([0.0, 0.1, -0.1, 0.17, 0.09])
    rng = np.random.default_rng(5)
    sa, sb = controller_init(plain), controller_init(never)
    for _ in range(20):
        meas = jnp.asarray(rng.normal(scale=0.05, size=5), jnp.float32)
        sa, qa = controller_step(plain, sa, sp, meas)
        sb, qb = controller_step(never, sb, sp, meas)
        np.testing.assert_allclose(np.asarray(qb), np.asarray(qa), rtol=1e-6, atol=1e-12)
    assert not np.any(np.asarray(sb.hold.mode))
    p = make_controller(vehicle32, _hold_gains(), hold=make_hold(band=0.2, dwell_s=0.2))
    st = controller_init(p)
    for _ in range(2):
        st, _ = controller_step(p, st, jnp.full(5, 0.05), jnp.zeros(5))
    held, q = controller_step(p, st, jnp.full(5, 0.05), jnp.zeros(5).at[2].set(jnp.nan))
    assert np.all(np.isfinite(np.asarray(q))) and int(held.faults) == 1
    for leaf_new, leaf_old in zip(jax.tree.leaves(held.hold), jax.tree.leaves(st.hold)):
        assert np.asarray(leaf_new)[2] == np.asarray(leaf_old)[2]
    for kw, match in ((dict(band=0.2, release=0.1), "release"), (dict(band=0.1, gain_scale=1.5), "gain_scale"),
                      (dict(band=-0.1), "hold_band"), (dict(band=0.1, command_filter=-1.0), "hold_command_filter")):
        with pytest.raises(ValueError, match=match):
            make_hold(**kw)
    with pytest.raises(ValueError, match="hold_dwell_s must be at least one control period"):
        make_controller(vehicle32, g, hold=make_hold(band=0.1, dwell_s=0.05))


_HOLD_TOML = """
[simulation]
duration_s = 1.0
[controller]
{body}
"""


@pytest.mark.parametrize("body,fragment", [
    ("hold_dwell_s = 1.0", "[controller] hold_dwell_s: needs [controller] hold_band"),
    ("hold_band = 0.1", "[controller] hold_band: expected a table of bands"),
    ("hold_band = {yaw_rad = 0.1}", "[controller] hold_band.yaw_rad: unknown key"),
    ("hold_band = {yaw_deg = -0.1}", "[controller] hold_band.yaw_deg: must be >= 0"),
    ("hold_band = {yaw_deg = 0.1}\nhold_release_band = {yaw_deg = 0.05}", "hold_release_band.yaw_deg: must be >="),
    ("hold_band = {yaw_deg = 0.1}\nhold_dwell_s = 0.01", "[controller] hold_dwell_s: 0.01 is outside [0.1, 60]"),
    ("hold_band = {yaw_deg = 0.1}\nhold_gain_scale = [0.5, 0.5]", "[controller] hold_gain_scale: expected a list of 5"),
    ("hold_band = {yaw_deg = 0.1}\nhold_gain_scale = 0", "[controller] hold_gain_scale: 0 is outside (0, 1]"),
    ("hold_band = {yaw_deg = 0.1}\nhold_command_filter_s = nan", "[controller] hold_command_filter_s: must be finite"),
    ("hold_band = {yaw_deg = 0.1}\nhold_error_filter_s = 90", "[controller] hold_error_filter_s: 90 is outside"),
])
def test_hold_keys_are_refused_naming_file_and_key(tmp_path, capsys, body, fragment):
    from jaxauv import cli
    from jaxauv.io import ConfigError, load_scenario

    path = tmp_path / "hold.toml"
    path.write_text(_HOLD_TOML.format(body=body))
    with pytest.raises(ConfigError) as err:
        load_scenario(path)
    assert str(path) in str(err.value) and fragment in str(err.value)
    out = tmp_path / "out"
    assert cli.main(["simulate", "--scenario", str(path), "--out", str(out)]) == 2
    captured = capsys.readouterr().err
    assert captured.count("\n") == 1 and fragment in captured and not out.exists()


def test_hold_keys_load_in_si_and_the_hardware_paths_refuse_them(tmp_path):
    from jaxauv.hil.deploy import validate
    from jaxauv.hil.export_c import check_supported
    from jaxauv.hil.models import World
    from jaxauv.io import ConfigError, load_scenario, load_scenario_with_seed

    path = tmp_path / "hold.toml"
    path.write_text(_HOLD_TOML.format(body="hold_band = {sway_m = 0.002, yaw_deg = 0.05}\n"
                                           "hold_release_band = {sway_m = 0.004, yaw_deg = 0.1}\n"
                                           "hold_dwell_s = 1.0\nhold_command_filter_s = [0, 0.5, 0.5, 0.5, 0.5]\n"
                                           "hold_gain_scale = 0.5\nhold_error_filter_s = 1.0"))
    _, scen = load_scenario(path)
    h = scen.hold
    np.testing.assert_allclose(np.asarray(h.band), [0, 0.002, 0, 0, np.radians(0.05)], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(h.release), [0, 0.004, 0, 0, np.radians(0.1)], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(h.dwell_s), 1.0)
    np.testing.assert_allclose(np.asarray(h.tau), [0, 0.5, 0.5, 0.5, 0.5])
    np.testing.assert_allclose(np.asarray(h.gain_scale), 0.5)
    np.testing.assert_allclose(np.asarray(h.error_tau), 1.0)
    assert load_scenario(tmp_path / "hold.toml")[1].hold is not None
    plain = tmp_path / "plain.toml"
    plain.write_text(_HOLD_TOML.format(body='logic = "hard"'))
    assert load_scenario(plain)[1].hold is None
    # the firmware has no hold mode: export-c, deploy and the HIL world refuse it, naming the key
    import os
    with open(os.path.join(os.path.dirname(jaxauv.__file__), "data", "table4_set1.toml")) as fh:
        text = fh.read()
    f = tmp_path / "held.toml"
    f.write_text(text.replace('logic = "hard"', 'logic = "hard"\nhold_band = {yaw_deg = 0.05}'))
    vehicle, scen, seed = load_scenario_with_seed(f)
    with pytest.raises(ValueError, match=r"^\[controller\] hold_band: the firmware has no hold mode"):
        check_supported(scen)
    with pytest.raises(ConfigError, match=r"held.toml: \[controller\] hold_band: the firmware has no hold mode"):
        validate(recommended_gains(), scen, "g.json", str(f))
    with pytest.raises(ConfigError, match=r"held.toml: \[controller\] hold_band: the hardware path"):
        World(vehicle, recommended_gains(), scen, seed, where=str(f))


@pytest.mark.parametrize("name", ["table4_set1", "table4_set2"])
def test_the_shipped_quiet_scenario_is_the_documented_hold_configuration(name):
    """jaxauv/data/table4_set{1,2}_quiet.toml carry the hold configuration docs/model.md §13 measured
    (tune_targets.py --hold with these values, both sets): the same numbers in SI, and the Table IV
    set otherwise (its setpoint, current and sensors)."""
    import dataclasses
    from importlib import resources

    from jaxauv.io import load_scenario

    _, quiet = load_scenario(str(resources.files("jaxauv") / "data" / f"{name}_quiet.toml"))
    _, plain = load_scenario(str(resources.files("jaxauv") / "data" / f"{name}.toml"))
    np.testing.assert_array_equal(np.asarray(quiet.setpoint), np.asarray(plain.setpoint))
    np.testing.assert_array_equal(np.asarray(quiet.current), np.asarray(plain.current))
    same = dataclasses.replace(quiet, hold=None, command_filter=plain.command_filter,
                               derivative_from_rate=plain.derivative_from_rate)
    assert jax.tree.structure(same) == jax.tree.structure(plain)
    assert all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in
               zip(jax.tree.leaves(same), jax.tree.leaves(plain)))
    assert plain.hold is None and quiet.derivative_from_rate == (False, True, False, True, True)
    np.testing.assert_allclose(np.asarray(quiet.command_filter), [1.0, 0.1, 0.1, 0.1, 0.1])
    h = quiet.hold
    d = np.pi / 180
    np.testing.assert_allclose(np.asarray(h.band), [0, 0.0015, 0.001, 0.15 * d, 0.1 * d], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(h.release), [0, 0.006, 0.004, 0.45 * d, 0.3 * d], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(h.dwell_s), 2.0)
    np.testing.assert_allclose(np.asarray(h.error_tau), 2.0)
    np.testing.assert_allclose(np.asarray(h.gain_scale), [1.0, 0.5, 0.5, 0.5, 0.5])
    np.testing.assert_allclose(np.asarray(h.tau), [0.0, 0.7, 0.7, 0.3, 0.3], rtol=1e-6)
