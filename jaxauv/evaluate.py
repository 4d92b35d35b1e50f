"""Step metrics of a trajectory, per controlled axis, in file units."""

from __future__ import annotations

import math

import numpy as np

from ._util import tick_times
from .jets import AXES
from .metrics import step_info
from .sensors import AXIS_STATE

#: Per axis: unit of the reported peak and error, and the scale from SI.
AXIS_UNITS = {"surge": ("mps", 1.0), "sway": ("m", 1.0), "heave": ("m", 1.0),
              "pitch": ("deg", 180.0 / math.pi), "yaw": ("deg", 180.0 / math.pi)}
STEP_TOL = 1e-9


def step_tolerance(dtype, *values) -> float:
    """The smallest step [SI] an axis can have in a run of ``dtype`` from/to ``values``: a step below the
    run's rounding is none (a float32 2 pi less a float64 one is 1.7e-7 rad)."""
    return max(STEP_TOL, 4.0 * float(np.finfo(dtype).eps) * max([1.0] + [abs(float(v)) for v in values]))


def step_final(axis: str, y0, yf):
    """The final value an axis's step is measured against, SI: the setpoint, except in yaw, where the
    controller wraps its error to [-pi, pi] and so turns the short way: ``y0 + wrap(yf - y0)`` (a
    heading of -170 deg from 170 deg is a 20 deg step to 190 deg, a 720 deg setpoint no step at all).
    Works on NumPy values and on traced ones."""
    if axis != "yaw":
        return yf
    import jax

    from ._util import wrap_angle

    # written as yf plus the whole turns removed, so a step under half a turn keeps yf's bits
    if isinstance(y0, jax.Array) or isinstance(yf, jax.Array):
        d = yf - y0
        return yf + (wrap_angle(d) - d)
    d = np.float64(yf) - np.float64(y0)  # float64 at the edges (jnp would round it to float32)
    return np.float64(yf) - 2.0 * np.pi * np.round(d / (2.0 * np.pi))


def step_finals(y0, yf):
    """:func:`step_final` of every axis at once, on (..., 5) values in AXES order (only yaw's can move):
    the setpoints ``yf`` the steps from ``y0`` are measured against.  NumPy or traced values."""
    import jax

    k = AXES.index("yaw")
    yaw = step_final("yaw", y0[..., k:k + 1], yf[..., k:k + 1])
    if isinstance(y0, jax.Array) or isinstance(yf, jax.Array):
        import jax.numpy as jnp

        return jnp.concatenate([yf[..., :k], yaw, yf[..., k + 1:]], axis=-1)
    return np.concatenate([np.asarray(yf, np.float64)[..., :k], yaw, np.asarray(yf, np.float64)[..., k + 1:]], axis=-1)


def axis_signal(traj, axis: str) -> np.ndarray:
    """The true (plant) signal an axis controls, SI: u, y, z, theta, psi."""
    field, i = AXIS_STATE[AXES.index(axis)]  # the same mapping perfect sensing uses
    return np.asarray(getattr(traj, field))[:, i]


def sample_times(traj) -> np.ndarray:
    """(N,) float64 tick times k * Ts with the decimal control period (``traj.t`` is k * Ts in the run's
    float type, whose rounding would show as 15.099999 s in a float32 run's metrics)."""
    t = np.asarray(traj.t)
    if t.shape[0] < 2:
        return t.astype(np.float64)
    return tick_times(t.shape[0], t[1] - t[0], t.dtype)


def _finite_or_none(x):
    x = float(x)
    return x if math.isfinite(x) else None


def trajectory_metrics(traj, band_pct: float = 2.0) -> dict:
    """``{axis: {rise_time_s, settling_time_s, settling_band_pct, overshoot_pct, peak_<u>, peak_time_s,
    steady_state_error_<u>} | None}``; settling times in a band of ``band_pct`` % of the step.

    ``<u>`` is the axis's file unit (:data:`AXIS_UNITS`: ``mps`` for surge,
    ``m`` for sway and heave, ``deg`` for pitch and yaw), so every number says
    its unit (:func:`metric_names` lists the keys of an axis).

    Measured on the plant's true state against the final setpoint, relative to
    the step from the initial value (in yaw the short way round, as the
    controller turns: :func:`step_final`); an axis whose setpoint equals its
    initial value has no step and gives ``None``.  Never-settled is ``None`` in JSON
    (NaN inside), never a made-up number.
    """
    t = sample_times(traj)
    sp = np.asarray(traj.setpoint, np.float64)
    out: dict = {}
    for k, axis in enumerate(AXES):
        y = axis_signal(traj, axis).astype(np.float64)
        y0 = y[0]
        yf = float(np.asarray(step_final(axis, y0, sp[-1, k])))
        if abs(yf - y0) <= step_tolerance(np.asarray(traj.eta).dtype, sp[-1, k], y0):
            out[axis] = None
            continue
        scale = AXIS_UNITS[axis][1]
        s = step_info(t, y * scale, y0 * scale, yf * scale, settling_threshold=band_pct / 100.0)
        values = (s.rise_time, s.settling_time, s.overshoot, s.peak, s.peak_time, s.steady_state_error)
        out[axis] = dict(zip(metric_names(axis), (_finite_or_none(x) for x in values)))
        out[axis]["settling_band_pct"] = float(band_pct)  # beside the settling time it qualifies
    return out


def metric_names(axis: str) -> tuple:
    """The keys of one axis's step metrics, units in the names (the peak and error in the axis's unit)."""
    unit = AXIS_UNITS[axis][0]
    return ("rise_time_s", "settling_time_s", "overshoot_pct", f"peak_{unit}", "peak_time_s",
            f"steady_state_error_{unit}")


def error_split(traj, window_s: float = 20.0) -> dict:
    """Where the final error of a run with sensors comes from, per axis, over its last ``window_s``.

    true - setpoint = (measurement - setpoint) + (true - measurement): the
    first part is what the controller leaves in the signal it acts on (its own
    steady-state offset), the second is the estimator's error.  Returns
    ``{axis: {"controller_offset_<unit>", "estimator_bias_<unit>",
    "estimator_std_<unit>"}}`` (means, and the estimator error's standard
    deviation) in the axis's file unit, against the final setpoint.  With
    perfect sensing the estimator terms are zero.
    """
    t = np.asarray(traj.t, np.float64)
    last = t >= t[-1] - window_s + 1e-9
    sp = np.asarray(traj.setpoint, np.float64)[-1]
    meas = np.asarray(traj.measurement, np.float64)[last]
    out = {}
    for k, axis in enumerate(AXES):
        unit, scale = AXIS_UNITS[axis]
        truth = axis_signal(traj, axis).astype(np.float64)[last]
        est = meas[:, k] - truth
        out[axis] = {f"controller_offset_{unit}": float(scale * np.mean(meas[:, k] - sp[k])),
                     f"estimator_bias_{unit}": float(scale * np.mean(est)),
                     f"estimator_std_{unit}": float(scale * np.std(est))}
    return out


def pump_activity_pct(traj, max_flow: float, window_s: float = 20.0) -> list:
    """Per pump, the RMS change of its delivered flow per control period over the last ``window_s``
    [% of full flow ``max_flow``] (how much the pumps chatter while the vehicle holds)."""
    t = np.asarray(traj.t, np.float64)
    q = np.asarray(traj.pump_flows, np.float64)
    last = t[1:] >= t[-1] - window_s + 1e-9
    dq = np.diff(q, axis=0)[last] / max_flow
    return [float(100.0 * np.sqrt(np.mean(np.square(dq[:, j])))) if len(dq) else 0.0 for j in range(q.shape[1])]


def run_metrics(traj, band_pct: float = 2.0, max_flow: float | None = None) -> dict:
    """Per-axis step metrics plus the run-level figures ``jaxauv evaluate`` and ``metrics.json`` report.

    ``max_flow`` [m^3/s] (the vehicle's full pump flow) adds ``pump_activity_pct``.
    """
    out = trajectory_metrics(traj, band_pct)
    out.update(contact_metrics(traj))
    out["sonar_fix_fraction"] = float(np.mean(np.asarray(traj.fix_valid)))
    out["controller_faults"] = int(np.asarray(traj.faults))
    if max_flow is not None:
        out["pump_activity_pct"] = pump_activity_pct(traj, max_flow)
    return out


def contact_metrics(traj) -> dict:
    """The run's wall contact: ``min_wall_clearance_m``, ``max_penetration_m``, ``wall_contact``,
    ``first_contact_time_s``, ``peak_contact_force_n``, ``contact_time_s`` (when the peak was),
    ``contact_station_m`` (body x: + nose, - tail), ``contact_angle_deg`` (around the pipe looking
    forward: 0 right, 90 top) and ``contact_place`` ("nose, upper left"); the place and times are
    None without contact.  A tick is in contact when the wall pushed (force > 0) or the hull's
    surface reached the wall at its start (clearance <= 0).
    """
    from .wall import describe_place

    t = np.asarray(traj.t, np.float64)
    clearance = np.asarray(traj.wall_clearance, np.float64)
    force = np.asarray(traj.contact_force, np.float64)
    touched = (force > 0.0) | (clearance <= 0.0)
    out = {"min_wall_clearance_m": float(np.min(clearance)),
           "max_penetration_m": float(max(0.0, -np.min(clearance))),
           "wall_contact": bool(np.any(touched)),
           "first_contact_time_s": float(t[np.argmax(touched)]) if np.any(touched) else None,
           "peak_contact_force_n": float(np.max(force)),
           "contact_time_s": None, "contact_station_m": None, "contact_angle_deg": None, "contact_place": None}
    if np.any(force > 0.0):
        i = int(np.argmax(force))
        station = float(np.asarray(traj.contact_station, np.float64)[i])
        angle = float(np.asarray(traj.contact_angle, np.float64)[i])
        out.update(contact_time_s=float(t[i]), contact_station_m=station, contact_angle_deg=math.degrees(angle),
                   contact_place=describe_place(station, angle))
    return out


def contact_warning(metrics: dict) -> str | None:
    """The one-line warning for a run that touched the wall (None if it did not)."""
    if not metrics.get("wall_contact"):
        return None
    where = (f"peak {metrics['peak_contact_force_n']:.2g} N at the {metrics['contact_place']}"
             if metrics.get("contact_place") else "surface at the wall")
    return (f"warning: hull touched the pipe wall at t = {metrics['first_contact_time_s']:.1f} s ({where}, "
            f"penetration up to {1e3 * metrics['max_penetration_m']:.2g} mm)")


def bang_bang_time(vehicle, axis: str, step: float) -> float:
    """Minimum rest-to-rest time [s] for a step of ``step`` (SI) on a rotational or lateral axis.

    Full thrust of the axis's switching-table row one way, then of the
    opposite row to stop, on the rigid body plus added mass alone: no damping,
    no restoring moment, instant pumps.  Accelerating at a1 and braking at a2
    covers ``step`` in ``sqrt(2 |step| (1/a1 + 1/a2))``.  It is a lower bound
    no controller of this plant can beat (damping only slows it further).
    """
    from .dynamics import jet_wrench, mass_diagonal
    from .jets import AXES, ROWS

    k = AXES.index(axis)
    dof = (0, 1, 2, 4, 5)[k]
    letter = "XYZMN"[k]
    table = np.asarray(vehicle.switching_table, np.float64)
    qmax = float(np.asarray(vehicle.pumps.max_flow))
    m = float(np.asarray(mass_diagonal(vehicle))[dof])
    sign = 1.0 if step >= 0 else -1.0
    push, brake = ("+", "-") if sign > 0 else ("-", "+")
    acc = [abs(float(np.asarray(jet_wrench(vehicle, qmax * table[ROWS.index(p + letter)], 0.0))[dof])) / m
           for p in (push, brake)]
    return math.sqrt(2.0 * abs(step) * (1.0 / acc[0] + 1.0 / acc[1]))
