"""One sample's vehicle and scenario: the nominal pytrees with the sample's values put in.

``perturb(base, layout, x, key)`` is pure JAX (it ``vmap``s over samples and
differentiates in ``x``), so a study never rebuilds a vehicle in Python per
sample.  The values act on the *truth* (hull, water, pumps, sensor hardware,
start pose); what the controller and the estimator were designed with stays
nominal (the switching table, the flow limit, the Kalman and attitude-filter
tuning), as on a real vehicle whose parameters are not known exactly.
"""

from __future__ import annotations

import dataclasses
import typing

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..pid import Gains
from ..simulate import Scenario
from ..vehicle import TABLE_II_NAMES, Vehicle
from .spread import Spread

#: Correlation time of the turbulence when the file gives only its intensity [s].
DEFAULT_TURBULENCE_TIME_S = 5.0
_INITIAL = {"initial.x_m": 0, "initial.y_m": 1, "initial.z_m": 2, "initial.roll_deg": 3, "initial.pitch_deg": 4,
            "initial.yaw_deg": 5}


class Base(typing.NamedTuple):
    """The nominal closed loop a study perturbs."""

    vehicle: Vehicle
    scenario: Scenario
    gains: Gains
    inertia_from_mass: bool
    """The scenario derives the inertias from the mass (no ``inertia_kgm2``): they scale with it."""
    seed: int
    """The scenario's ``[sensors] seed``."""


Layout = tuple  # ((name, start, size, shape), ...): static description of a values vector


def layout(spread: Spread) -> Layout:
    return tuple((q.name, s.start, q.size, q.shape) for q, s in spread.slices())


def to_si(spread: Spread, values: np.ndarray) -> np.ndarray:
    """(n, dims) values in file units -> SI (degrees to radians; float64)."""
    out = np.array(values, np.float64, copy=True)
    for q, s in spread.slices():
        if q.name.endswith("_deg") or q.name.endswith("_dps"):
            out[:, s] = np.radians(out[:, s])
    return out


def nominal_values(spread: Spread, nominal: dict) -> np.ndarray:
    """(dims,) the scenario's own value of each quantity (file units): the unperturbed sample."""
    out = []
    for q in spread.quantities:
        if q.name == "pumps.gain":
            v = np.ones(7)
        elif q.name in ("pumps.stuck_off", "environment.turbulence_intensity_mps"):
            v = np.zeros(q.size)
        elif q.name == "environment.turbulence_time_scale_s":
            v = np.array([DEFAULT_TURBULENCE_TIME_S])
        elif q.name in ("sensors.mount_offsets_m",):
            v = np.zeros(9) if nominal.get(q.name) is None else np.asarray(nominal[q.name], float).reshape(-1)
        elif q.name == "sensors.angle_errors_deg" and nominal.get(q.name) is None:
            v = np.zeros(3)
        elif q.name == "vehicle.inertia_kgm2" and nominal.get(q.name) is None:
            v = np.full(3, np.nan)  # filled by the caller from the built vehicle
        else:
            v = np.broadcast_to(np.asarray(nominal[q.name], float), q.shape).reshape(-1)
        out.append(np.asarray(v, float).reshape(-1))
    return np.concatenate(out)


def ou_current(mean, intensity, time_scale, period, ticks: int, key):
    """(ticks, 3) current: ``mean`` plus a stationary Ornstein-Uhlenbeck process.

    Exact discretisation at the control period: w_{k+1} = a w_k + s sqrt(1 - a^2) xi,
    a = exp(-period / time_scale), w_0 ~ N(0, s^2); held over each period.
    """
    dtype = mean.dtype
    a = jnp.exp(-period / time_scale)
    xi = jax.random.normal(key, (ticks, 3), dtype)
    w0 = intensity * xi[0]

    def step(w, x):
        w = a * w + intensity * jnp.sqrt(1.0 - a * a) * x
        return w, w
    _, rest = jax.lax.scan(step, w0, xi[1:])
    return mean + jnp.concatenate([w0[None], rest], axis=0)


def perturb(base: Base, lay: Layout, x, key):
    """``(vehicle, scenario)`` of one sample with SI values ``x`` (dims,); ``key`` drives the turbulence."""
    v, sc = base.vehicle, base.scenario
    dtype = v.mass.dtype
    x = jnp.asarray(x, dtype)
    got = {name: (x[start:start + size].reshape(shape) if shape else x[start]) for name, start, size, shape in lay}
    hydro = v.hydro
    for n in TABLE_II_NAMES:
        if f"vehicle.{n}" in got:
            hydro = dataclasses.replace(hydro, **{n: -jnp.abs(got[f"vehicle.{n}"])})
    changes = {"hydro": hydro}
    if "vehicle.mass_kg" in got:
        changes["mass"] = got["vehicle.mass_kg"]
        if base.inertia_from_mass:  # the slender-cylinder inertias are linear in the mass
            changes["inertia"] = v.inertia * (got["vehicle.mass_kg"] / v.mass)
    if "vehicle.inertia_kgm2" in got:
        changes["inertia"] = got["vehicle.inertia_kgm2"]
    for key_, field in (("vehicle.bg_m", "bg"), ("vehicle.buoyancy_ratio", "buoyancy_ratio"),
                        ("vehicle.rho_kgpm3", "rho")):
        if key_ in got:
            changes[field] = got[key_]
    jets = v.jets
    area = jets.area
    if "vehicle.A_1_m2" in got:
        area = area.at[:6].set(got["vehicle.A_1_m2"])
    if "vehicle.A_7_m2" in got:
        area = area.at[6].set(got["vehicle.A_7_m2"])
    lever = got.get("vehicle.L_J_m", jets.lever)
    changes["jets"] = eqx.tree_at(lambda j: (j.area, j.lever), jets, (area, lever))
    if "vehicle.pump_time_constant_s" in got:
        changes["pumps"] = eqx.tree_at(lambda p: p.time_constant, v.pumps, got["vehicle.pump_time_constant_s"])
    # tree_at, not replace: the switching table stays the nominal design's, not re-derived
    vehicle = eqx.tree_at(lambda m: [getattr(m, k) for k in changes], v, list(changes.values()))

    s_changes = {}
    if "environment.current_mps" in got:
        s_changes["current"] = got["environment.current_mps"]
    if "environment.turbulence_intensity_mps" in got:
        mean = s_changes.get("current", sc.current.astype(dtype))
        tau = got.get("environment.turbulence_time_scale_s", jnp.asarray(DEFAULT_TURBULENCE_TIME_S, dtype))
        s_changes["current"] = ou_current(mean, got["environment.turbulence_intensity_mps"], tau,
                                          sc.control_period.astype(dtype), sc.ticks, key)
    gain = None
    if "pumps.gain" in got:
        gain = got["pumps.gain"]
    if "pumps.stuck_off" in got:
        gain = (jnp.ones(7, dtype) if gain is None else gain) * (1.0 - got["pumps.stuck_off"])
    if gain is not None:
        s_changes["pump_gain"] = gain
    eta0 = sc.eta0.astype(dtype)
    for name, i in _INITIAL.items():
        if name in got:
            eta0 = eta0.at[i].set(got[name])
    s_changes["eta0"] = eta0
    if sc.sensors is not None:
        s_changes["sensors"] = _sensors(sc.sensors, got)
    fields = list(s_changes)
    scenario = eqx.tree_at(lambda m: [getattr(m, k) for k in fields], sc, [s_changes[k] for k in fields],
                           is_leaf=lambda n: n is None)
    return vehicle, scenario


def _sensors(sens, got):
    ch = {}
    for name, field in (("sensors.sonar_noise_m", "range_noise"), ("sensors.sonar_dropout", "dropout"),
                        ("sensors.sonar_spike_rate", "spike"), ("sensors.sound_speed_ratio", "sound_speed_ratio"),
                        ("sensors.surge_noise_mps", "surge_noise")):
        if name in got:
            ch[field] = got[name]
    imu = sens.imu
    for name, field in (("sensors.imu_attitude_noise_deg", "attitude_noise"),
                        ("sensors.imu_rate_noise_dps", "rate_noise"),
                        ("sensors.imu_accel_noise_mps2", "accel_noise"),
                        ("sensors.imu_attitude_bias_deg", "attitude_bias")):
        if name in got:
            imu = eqx.tree_at(lambda m, f=field: getattr(m, f), imu,
                              jnp.broadcast_to(got[name], jnp.shape(getattr(imu, field))))
    ch["imu"] = imu
    sonars = sens.sonars
    if "sensors.mount_offsets_m" in got:
        sonars = eqx.tree_at(lambda s: s.mounts, sonars, sens.nominal.mounts + got["sensors.mount_offsets_m"])
    if "sensors.angle_errors_deg" in got:
        sonars = eqx.tree_at(lambda s: s.angle_errors, sonars, got["sensors.angle_errors_deg"])
    ch["sonars"] = sonars
    fields = list(ch)
    return eqx.tree_at(lambda m: [getattr(m, k) for k in fields], sens, [ch[k] for k in fields])


def check_sensors_needed(spread: Spread, scenario: Scenario, scenario_path: str):
    """Sensor quantities need a scenario with sensors."""
    from ..io import ConfigError

    if scenario.sensors is None:
        for q in spread.quantities:
            if q.name.startswith("sensors."):
                raise ConfigError(f"{spread.path}: [{q.name}]: the scenario {scenario_path} has "
                                  f"[sensors] enabled = false, nothing to perturb")

