"""jaxauv.rollout against an independent plain-NumPy implementation (tests/numpy_oracle.py).

Both run in float64, so the closed loops must agree to rounding: 1e-9 absolute
on eta and nu, 1e-9 relative to Q_max on the flows.
"""

import math
import os
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxauv
from jaxauv.pid import Gains

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from numpy_oracle import oracle_rollout  # noqa: E402

TOL = 1e-9
# Table IV, configuration 1: surge, sway, heave, pitch, yaw; current in the earth frame.
SETPOINT = [0.0, 0.1, -0.1, math.radians(10.0), math.radians(5.0)]
CURRENT = [-0.05, 0.0, 0.0]
DURATION = 5.0  # 50 control ticks, 500 RK4 steps: keeps the Python oracle fast


@pytest.fixture(autouse=True)
def _float64():
    # Scoped rather than global so other test modules keep their own dtype.
    with jax.enable_x64(True):
        yield


@pytest.fixture(scope="module")
def vehicle():
    with jax.enable_x64(True):
        v = jaxauv.paper_vehicle()
    assert v.mass.dtype == jnp.float64
    return v


def _gains():
    f = lambda x: jnp.asarray(x, jnp.float64)  # noqa: E731
    return Gains(P=f([1.0, 10.0, 20.0, 20.0, 40.0]), I=f([0.5, 0.1, 0.1, 1.0, 1.0]),
                 D=f([5.0, 100.0, 100.0, 80.0, 120.0]), N=f([10.0] * 5))


_rollout = eqx.filter_jit(jaxauv.rollout)


def _compare(vehicle, gains, scenario):
    traj = _rollout(vehicle, gains, scenario)
    assert traj.eta.dtype == jnp.float64
    ref = oracle_rollout(vehicle, gains, scenario)
    q_max = float(vehicle.pumps.max_flow)
    diff = {
        "t": np.max(np.abs(np.asarray(traj.t) - ref["t"])),
        "eta": np.max(np.abs(np.asarray(traj.eta) - ref["eta"])),
        "nu": np.max(np.abs(np.asarray(traj.nu) - ref["nu"])),
        "flows/Qmax": np.max(np.abs(np.asarray(traj.flows) - ref["flows"])) / q_max,
        "pump_flows/Qmax": np.max(np.abs(np.asarray(traj.pump_flows) - ref["pump_flows"])) / q_max,
        "measurement": np.max(np.abs(np.asarray(traj.measurement) - ref["measurement"])),
        "command": np.max(np.abs(np.asarray(traj.command) - ref["command"])),
    }
    print(scenario.mixer, scenario.actuation, {k: f"{v:.2e}" for k, v in diff.items()})
    bad = {k: v for k, v in diff.items() if not v <= TOL}
    assert not bad, f"JAX and NumPy oracle disagree: {bad}"
    assert int(traj.faults) == ref["faults"] == 0
    return traj, ref


@pytest.mark.parametrize("actuation", ["flow", "thrust"])
@pytest.mark.parametrize("mixer", ["clip", "desaturate"])
def test_rollout_matches_numpy_oracle(vehicle, mixer, actuation):
    scenario = jaxauv.make_scenario(SETPOINT, current=CURRENT, duration=DURATION, mixer=mixer,
                                    actuation=actuation)
    traj, ref = _compare(vehicle, _gains(), scenario)
    # the test must exercise the nonlinear paths, not a quiet linear regime
    assert np.any(np.abs(ref["command"]) >= 1.0), "no PID output saturated"
    if mixer == "desaturate":
        assert np.any(ref["desat_peak"] > 1.0), "desaturation never engaged"
    assert np.max(np.abs(ref["eta"][:, 2])) > 1e-3 and np.max(np.abs(ref["nu"][:, 0])) > 1e-3


def _options_scenario(**kw):
    psi0 = math.radians(-178.0)  # setpoint - psi0 = 183 deg: the yaw error must wrap to -177 deg
    assert SETPOINT[4] - psi0 > math.pi
    return jaxauv.make_scenario(
        SETPOINT, current=[-0.05, 0.02, 0.01], duration=3.0, mixer="desaturate", actuation="thrust",
        derivative_on_measurement=True, output_limit=0.8, command_filter=[0.0, 0.2, 0.5, 0.1, 0.3],
        eta0=[0.0, 0.0, 0.0, math.radians(5.0), math.radians(-3.0), psi0],
        nu0=[0.05, -0.02, 0.01, 0.05, -0.02, 0.03], **kw)


def test_rollout_matches_oracle_options(vehicle):
    """Derivative on measurement, a lower output limit, a wrapped yaw error, a moving start, the
    command low-pass (tau 0 on surge: passed through)."""
    scenario = _options_scenario()
    traj, _ = _compare(vehicle, _gains(), scenario)
    # the filter acts: the commands differ from an unfiltered run's by far more than the tolerance
    plain = _rollout(vehicle, _gains(), eqx.tree_at(lambda s: s.command_filter, scenario, None,
                                                      is_leaf=lambda x: x is None))
    assert np.max(np.abs(np.asarray(plain.command) - np.asarray(traj.command))) > 0.05


def test_rollout_matches_oracle_rate_form(vehicle):
    """derivative_from_rate on heave, pitch and yaw (sway still differenced), perfect sensing, a moving
    start, small steps (so the outputs stay off their limit and the D path shows): the D path from the true
    rate."""
    from numpy_oracle import OracleParams

    def scenario(**kw):
        return jaxauv.make_scenario(
            [0.0, 0.02, -0.02, math.radians(2.0), math.radians(2.0)], current=[-0.05, 0.02, 0.01], duration=3.0,
            mixer="desaturate", actuation="thrust", output_limit=0.8, command_filter=[0.0, 0.2, 0.5, 0.1, 0.3],
            eta0=[0.0, 0.0, 0.0, math.radians(1.0), math.radians(-3.0), math.radians(1.0)],
            nu0=[0.05, -0.02, 0.01, 0.05, -0.005, 0.03], **kw)

    rated = scenario(derivative_from_rate=["heave", "pitch", "yaw"])
    _, ref = _compare(vehicle, _gains(), rated)
    assert OracleParams(vehicle, _gains(), rated).rate_axes == (False, False, True, True, True)
    assert np.all(np.abs(ref["command"]) < 0.8)
    # the two forms differ by far more than the tolerance (so the match above is the rate form's)
    differenced = oracle_rollout(vehicle, _gains(), scenario())
    gap = np.max(np.abs(ref["command"] - differenced["command"]), axis=0)
    assert np.all(gap[2:] > 0.01), gap


def test_rollout_matches_oracle_hold_mode(vehicle):
    """The hold mode (a filtered error, a dwell, a gain scale with the integrator's bumpless take-over, the
    hold low-pass beside the command low-pass): the vehicle starts near its setpoint, so the axes enter hold
    within the run; a step at 2 s takes them out.  Perfect sensing, the rate form on pitch and yaw."""
    from jaxauv.controller import make_hold

    ticks = 40
    sp = np.zeros((ticks, 5))
    sp[20:] = [0.0, 0.03, -0.03, math.radians(2.0), math.radians(3.0)]
    hold = make_hold(band=[0.01, 0.004, 0.004, math.radians(0.5), math.radians(0.5)],
                     release=[0.02, 0.01, 0.01, math.radians(1.0), math.radians(1.0)], dwell_s=0.3,
                     command_filter=[0.5, 0.3, 0.3, 0.4, 0.4], gain_scale=[0.5, 0.4, 0.5, 0.6, 0.3],
                     error_filter=0.2, dtype=jnp.float64)

    def scenario(**kw):
        return jaxauv.make_scenario(
            sp, current=[-0.05, 0.0, 0.0], duration=ticks * 0.1, mixer="desaturate", actuation="thrust",
            output_limit=0.8, command_filter=[0.0, 0.2, 0.0, 0.1, 0.0], derivative_from_rate=["pitch", "yaw"],
            eta0=[0.0, 0.001, -0.001, 0.0, math.radians(0.1), math.radians(-0.1)], **kw)

    traj, ref = _compare(vehicle, _gains(), scenario(hold=hold))
    modes = ref["hold"]
    assert np.all(modes[:20].any(axis=0)), "some axis never entered hold"
    assert not np.any(modes[21:24, 1:]), "the step did not take sway..yaw out of hold"
    plain = oracle_rollout(vehicle, _gains(), scenario())
    assert np.max(np.abs(plain["command"] - ref["command"])) > 0.01
