"""Files at the boundary: scenario TOML, gains JSON, trajectory CSV.

These formats are a public interface.  Every key carries its unit; unknown
keys are errors; every error is a :class:`ConfigError` whose one-line message
names the file and the key.
"""

from __future__ import annotations

import json
import math
import os
import tomllib
import typing
from importlib import resources

import numpy as np

from ._util import as_float
from .jets import AXES
from .pid import Gains
from .simulate import Scenario, make_scenario
from .vehicle import COEFFICIENT_SETS, TABLE_II_NAMES, Vehicle, coefficients, make_vehicle
from .jets import paper_jets


class ConfigError(ValueError):
    """Bad input file: the message is one line, ``file: key: what is wrong``."""


# key -> (unit kind, default).  The unit kind drives the wrong-unit hint.
_SECTIONS: dict[str, dict[str, object]] = {
    "vehicle": {"coefficients": "paper", "mass_kg": 2.5, "length_m": 1.15, "frontal_area_m2": 0.007854,
                "volume_m3": 0.005655, "rho_kgpm3": 1000.0, "bg_m": 0.002, "buoyancy_ratio": 1.0,
                "inertia_kgm2": None, "A_1_m2": None, "A_7_m2": None, "L_J_m": None,
                "pump_max_flow_lps": 0.03, "pump_time_constant_s": 0.2,
                **{name: None for name in TABLE_II_NAMES}},
    "environment": {"current_mps": [0.0, 0.0, 0.0], "pipe_diameter_m": 0.4},
    "simulation": {"duration_s": 60.0, "dt_s": 0.01, "control_period_s": 0.1},
    "initial": {"x_m": 0.0, "y_m": 0.0, "z_m": 0.0, "roll_deg": 0.0, "pitch_deg": 0.0, "yaw_deg": 0.0},
    "setpoint": {"surge_mps": 0.0, "sway_m": 0.0, "heave_m": 0.0, "pitch_deg": 0.0, "yaw_deg": 0.0},
    "sensors": {"enabled": True, "seed": 0, "estimator": "kalman", "sonar_noise_m": 0.002, "sonar_lsb_m": 0.001,
                "sonar_dropout": 0.01, "sonar_spike_rate": 0.005, "sound_speed_ratio": 1.0,
                "sonar_period_s": None, "sonar_max_range_m": 2.0, "mount_offsets_m": None,
                "angle_errors_deg": None, "bias_correction_m": [0.0, 0.0], "imu_attitude_noise_deg": 0.1,
                "imu_rate_noise_dps": 0.1, "imu_accel_noise_mps2": 0.015, "imu_attitude_bias_deg": [0.0, 0.0, 0.0],
                "imu_quantise": True, "imu_reset_samples": 1, "imu_drift_deg_per_sqrt_s": None, "attitude_filter": True, "surge_noise_mps": 0.002, "sliding_window_s": 15.0,
                "kalman_accel_noise_mps2": 0.02},
    "controller": {"logic": "hard", "smoothing": 0.05, "mixer": "desaturate", "actuation": "thrust", "form": "parallel",
                   "anti_windup": True, "derivative_on_measurement": True, "output_limit": 1.0},
}
_UNIT_SUFFIXES = ("_mps2", "_kg", "_m", "_m2", "_m3", "_mps", "_dps", "_deg", "_rad", "_s", "_ms", "_min", "_lps",
                  "_kgpm3", "_kgm2", "_mm", "_cm", "_ft", "_kn", "_h", "_lpm", "_m3ps")
_CHOICES = {"logic": ("hard", "smooth"), "mixer": ("clip", "desaturate"), "actuation": ("thrust", "flow"),
            "form": ("parallel", "ideal")}


def _stem(key: str) -> str:
    for suf in sorted(_UNIT_SUFFIXES, key=len, reverse=True):
        if key.endswith(suf):
            return key[: -len(suf)]
    return key


def _unknown(path, section, key, known) -> ConfigError:
    same = [k for k in known if _stem(k) == _stem(key) and _stem(key) != key]
    if same:
        return ConfigError(f"{path}: [{section}] {key}: wrong unit, this quantity is given as '{same[0]}'")
    return ConfigError(f"{path}: [{section}] {key}: unknown key (known: {', '.join(sorted(known))})")


def _number(path, where, value, *, positive=False, nonnegative=False):
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{path}: {where}: expected a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ConfigError(f"{path}: {where}: must be finite, got {value}")
    if positive and value <= 0:
        raise ConfigError(f"{path}: {where}: must be > 0, got {value}")
    if nonnegative and value < 0:
        raise ConfigError(f"{path}: {where}: must be >= 0, got {value}")
    return value


def _vector(path, where, value, n):
    if not isinstance(value, list) or len(value) != n:
        raise ConfigError(f"{path}: {where}: expected a list of {n} numbers, got {value!r}")
    return [_number(path, f"{where}[{i}]", x) for i, x in enumerate(value)]


def read_toml(path) -> dict:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: malformed TOML: {exc}") from None


def _sections(path, doc: dict, allowed: dict) -> dict:
    out = {}
    for section, body in doc.items():
        if section not in allowed:
            raise ConfigError(f"{path}: [{section}]: unknown section (known: {', '.join(allowed)})")
        if not isinstance(body, dict):
            raise ConfigError(f"{path}: {section}: expected a [{section}] table")
        for key in body:
            if key not in allowed[section]:
                raise _unknown(path, section, key, allowed[section])
        out[section] = {**{k: v for k, v in allowed[section].items()}, **body}
    for section in allowed:
        out.setdefault(section, dict(allowed[section]))
    return out


def vehicle_from_table(path, v: dict) -> Vehicle:
    """A :class:`Vehicle` from a [vehicle] table (already key-checked)."""
    name = v["coefficients"]
    if name not in COEFFICIENT_SETS:
        raise ConfigError(f"{path}: [vehicle] coefficients: unknown set {name!r} "
                          f"(choose {', '.join(COEFFICIENT_SETS)})")
    over = {k: _number(path, f"[vehicle] {k}", v[k]) for k in TABLE_II_NAMES if v.get(k) is not None}
    length = _number(path, "[vehicle] length_m", v["length_m"], positive=True)
    hydro = coefficients(name, length=length, **over)
    base = paper_jets()
    area_side = float(np.asarray(base.area)[0]) if v["A_1_m2"] is None else _number(
        path, "[vehicle] A_1_m2", v["A_1_m2"], positive=True)
    area_surge = float(np.asarray(base.area)[6]) if v["A_7_m2"] is None else _number(
        path, "[vehicle] A_7_m2", v["A_7_m2"], positive=True)
    lever = float(np.asarray(base.lever)) if v["L_J_m"] is None else _number(
        path, "[vehicle] L_J_m", v["L_J_m"], positive=True)
    inertia = None if v["inertia_kgm2"] is None else _vector(path, "[vehicle] inertia_kgm2", v["inertia_kgm2"], 3)
    if inertia is not None and min(inertia) <= 0:
        raise ConfigError(f"{path}: [vehicle] inertia_kgm2: must be > 0, got {inertia}")
    return make_vehicle(
        mass=_number(path, "[vehicle] mass_kg", v["mass_kg"], positive=True),
        length=length,
        frontal_area=_number(path, "[vehicle] frontal_area_m2", v["frontal_area_m2"], positive=True),
        volume=_number(path, "[vehicle] volume_m3", v["volume_m3"], positive=True),
        rho=_number(path, "[vehicle] rho_kgpm3", v["rho_kgpm3"], positive=True),
        bg=_number(path, "[vehicle] bg_m", v["bg_m"], nonnegative=True),
        buoyancy_ratio=_number(path, "[vehicle] buoyancy_ratio", v["buoyancy_ratio"], positive=True),
        inertia=inertia, hydro=hydro, jets=paper_jets(area_side, area_surge, lever),
        max_flow=_number(path, "[vehicle] pump_max_flow_lps", v["pump_max_flow_lps"], positive=True) * 1e-3,
        pump_time_constant=_number(path, "[vehicle] pump_time_constant_s", v["pump_time_constant_s"],
                                   positive=True),
    )


def _bool(path, where, value):
    if not isinstance(value, bool):
        raise ConfigError(f"{path}: {where}: expected true or false, got {value!r}")
    return value


def _count(path, where, value, minimum=1):
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ConfigError(f"{path}: {where}: expected an integer >= {minimum}, got {value!r}")
    return value


def sensors_from_table(path, t: dict, period: float, pipe_diameter: float, hull_radius: float):
    """A :class:`~jaxauv.sensors.Sensors` from a [sensors] table, or None when disabled; and the seed."""
    from .imu import IMU, paper_imu
    from .sensors import ESTIMATORS, make_sensors

    enabled = _bool(path, "[sensors] enabled", t["enabled"])
    seed = _count(path, "[sensors] seed", t["seed"], minimum=0)
    if not enabled:
        return None, seed
    if t["estimator"] not in ESTIMATORS:
        raise ConfigError(f"{path}: [sensors] estimator: {t['estimator']!r} is not one of {', '.join(ESTIMATORS)}")
    num = lambda k, **kw: _number(path, f"[sensors] {k}", t[k], **kw)  # noqa: E731
    sonar_period = period if t["sonar_period_s"] is None else num("sonar_period_s", positive=True)
    every = sonar_period / period
    if every < 1 or abs(every - round(every)) > 1e-6:
        raise ConfigError(f"{path}: [sensors] sonar_period_s: {sonar_period} s is not a whole multiple of the "
                          f"control period {period} s")
    offsets = None
    if t["mount_offsets_m"] is not None:
        rows = t["mount_offsets_m"]
        if not isinstance(rows, list) or len(rows) != 3:
            raise ConfigError(f"{path}: [sensors] mount_offsets_m: expected 3 rows [x, y, z], got {rows!r}")
        offsets = [_vector(path, f"[sensors] mount_offsets_m[{i}]", r, 3) for i, r in enumerate(rows)]
    errors = None
    if t["angle_errors_deg"] is not None:
        errors = [math.radians(x) for x in _vector(path, "[sensors] angle_errors_deg", t["angle_errors_deg"], 3)]
    base = paper_imu(period, quantise=_bool(path, "[sensors] imu_quantise", t["imu_quantise"]))
    imu = IMU(attitude_noise=math.radians(num("imu_attitude_noise_deg", nonnegative=True)),
              rate_noise=math.radians(num("imu_rate_noise_dps", nonnegative=True)),
              accel_noise=num("imu_accel_noise_mps2", nonnegative=True),
              attitude_bias=[math.radians(x) for x in
                             _vector(path, "[sensors] imu_attitude_bias_deg", t["imu_attitude_bias_deg"], 3)],
              attitude_drift=(base.attitude_drift if t["imu_drift_deg_per_sqrt_s"] is None else
                              [math.radians(x) for x in _vector(path, "[sensors] imu_drift_deg_per_sqrt_s",
                                                                t["imu_drift_deg_per_sqrt_s"], 3)]),
              period=period, quantise=base.quantise,
              reset_samples=_count(path, "[sensors] imu_reset_samples", t["imu_reset_samples"]))
    if num("sonar_max_range_m", positive=True) <= pipe_diameter:
        raise ConfigError(f"{path}: [sensors] sonar_max_range_m: {t['sonar_max_range_m']} m does not reach across "
                          f"the {pipe_diameter} m pipe")
    for k in ("sonar_dropout", "sonar_spike_rate"):
        if not 0.0 <= num(k) <= 1.0:
            raise ConfigError(f"{path}: [sensors] {k}: a probability must be in [0, 1], got {t[k]}")
    sensors = make_sensors(
        hull_radius=hull_radius, period=period, range_noise=num("sonar_noise_m", nonnegative=True),
        range_lsb=num("sonar_lsb_m", positive=True), dropout=num("sonar_dropout"), spike=num("sonar_spike_rate"),
        sound_speed_ratio=num("sound_speed_ratio", positive=True), mount_offsets=offsets, angle_errors=errors,
        bias_correction=_vector(path, "[sensors] bias_correction_m", t["bias_correction_m"], 2),
        surge_noise=num("surge_noise_mps", nonnegative=True), imu=imu, sonar_every=int(round(every)),
        estimator=t["estimator"], sliding_window_s=num("sliding_window_s", positive=True),
        kalman_accel_noise=num("kalman_accel_noise_mps2", nonnegative=True),
        max_range=num("sonar_max_range_m", positive=True),
        attitude_filter=_bool(path, "[sensors] attitude_filter", t["attitude_filter"]))
    return sensors, seed


def scenario_from_doc(path, doc: dict) -> tuple[Vehicle, Scenario]:
    vehicle, scenario, _ = _scenario_and_seed(path, doc)
    return vehicle, scenario


#: Sections a tuning file adds to a scenario (:func:`load_tuning`); the scenario loader ignores them.
TUNING_SECTIONS = ("targets", "tuning", "cases")


def _scenario_and_seed(path, doc: dict):
    s = _sections(path, {k: v for k, v in doc.items() if k not in TUNING_SECTIONS}, _SECTIONS)
    vehicle = vehicle_from_table(path, s["vehicle"])
    sim = s["simulation"]
    duration = _number(path, "[simulation] duration_s", sim["duration_s"], positive=True)
    dt = _number(path, "[simulation] dt_s", sim["dt_s"], positive=True)
    period = _number(path, "[simulation] control_period_s", sim["control_period_s"], positive=True)
    ratio = period / dt
    if ratio < 1 or abs(ratio - round(ratio)) > 1e-6:
        raise ConfigError(f"{path}: [simulation] control_period_s: {period} s is not a whole multiple of "
                          f"dt_s = {dt} s")
    if duration < period:
        raise ConfigError(f"{path}: [simulation] duration_s: {duration} s is shorter than one control period")
    ini, sp, c = s["initial"], s["setpoint"], s["controller"]
    eta0 = [_number(path, f"[initial] {k}", ini[k]) for k in ("x_m", "y_m", "z_m")]
    eta0 += [math.radians(_number(path, f"[initial] {k}", ini[k])) for k in ("roll_deg", "pitch_deg", "yaw_deg")]
    setpoint = [_number(path, "[setpoint] surge_mps", sp["surge_mps"]),
                _number(path, "[setpoint] sway_m", sp["sway_m"]),
                _number(path, "[setpoint] heave_m", sp["heave_m"]),
                math.radians(_number(path, "[setpoint] pitch_deg", sp["pitch_deg"])),
                math.radians(_number(path, "[setpoint] yaw_deg", sp["yaw_deg"]))]
    for key, choices in _CHOICES.items():
        if c[key] not in choices:
            raise ConfigError(f"{path}: [controller] {key}: {c[key]!r} is not one of {', '.join(choices)}")
    for key in ("anti_windup", "derivative_on_measurement"):
        if not isinstance(c[key], bool):
            raise ConfigError(f"{path}: [controller] {key}: expected true or false, got {c[key]!r}")
    diameter = _number(path, "[environment] pipe_diameter_m", s["environment"]["pipe_diameter_m"], positive=True)
    if diameter <= 2 * float(vehicle.radius):
        raise ConfigError(f"{path}: [environment] pipe_diameter_m: {diameter} m does not fit the hull "
                          f"(diameter {2 * float(vehicle.radius):.3f} m)")
    sensors, seed = sensors_from_table(path, s["sensors"], period, diameter, float(vehicle.radius))
    scenario = make_scenario(
        setpoint, current=_vector(path, "[environment] current_mps", s["environment"]["current_mps"], 3),
        pipe_diameter=diameter, sensors=sensors,
        eta0=eta0, duration=duration, dt=dt, control_period=period, logic=c["logic"], mixer=c["mixer"],
        actuation=c["actuation"],
        smoothing=_number(path, "[controller] smoothing", c["smoothing"], positive=True),
        output_limit=_number(path, "[controller] output_limit", c["output_limit"], positive=True),
        form=c["form"], anti_windup=c["anti_windup"],
        derivative_on_measurement=c["derivative_on_measurement"],
    )
    return vehicle, scenario, seed


def load_scenario(path) -> tuple[Vehicle, Scenario]:
    """``vehicle, scenario = load_scenario("S.toml")``; raises :class:`ConfigError`.

    A scenario with sensors needs a PRNG key to run: ``[sensors] seed`` is what
    the CLI uses (:func:`load_scenario_with_seed`).
    """
    return scenario_from_doc(path, read_toml(path))


def load_scenario_with_seed(path):
    """``vehicle, scenario, seed``: the scenario and its ``[sensors] seed``."""
    return _scenario_and_seed(path, read_toml(path))


def _reject_constant(token):
    raise ValueError(token)


def gains_from_dict(path, doc) -> Gains:
    if not isinstance(doc, dict):
        raise ConfigError(f"{path}: expected an object with keys {', '.join(AXES)}")
    for axis in doc:
        if axis not in AXES:
            raise ConfigError(f"{path}: {axis}: unknown axis (known: {', '.join(AXES)})")
    table = {}
    for axis in AXES:
        if axis not in doc:
            raise ConfigError(f"{path}: {axis}: missing axis")
        body = doc[axis]
        if not isinstance(body, dict):
            raise ConfigError(f"{path}: {axis}: expected {{\"P\":..,\"I\":..,\"D\":..,\"N\":..}}")
        for key in body:
            if key not in "PIDN" or len(key) != 1:
                raise ConfigError(f"{path}: {axis}.{key}: unknown gain (known: P, I, D, N)")
        table[axis] = {}
        for key in "PIDN":
            if key not in body:
                raise ConfigError(f"{path}: {axis}.{key}: missing gain")
            table[axis][key] = _number(path, f"{axis}.{key}", body[key], positive=(key == "N"))
    return Gains.from_dict(table)


def load_gains(path) -> Gains:
    """Gains from a JSON file ``{"surge": {"P":..,"I":..,"D":..,"N":..}, ...}``."""
    try:
        with open(path) as fh:
            doc = json.load(fh, parse_constant=_reject_constant)
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except ValueError as exc:  # JSONDecodeError, or NaN/Infinity literals
        raise ConfigError(f"{path}: malformed JSON or non-finite number: {exc}") from None
    return gains_from_dict(path, doc)


def paper_gains() -> Gains:
    """Table VI exactly as printed (columns read as Ki, Kp, Kd, N); see docs/model.md."""
    return _packaged("paper_gains.json")


def recommended_gains() -> Gains:
    """The project's recommended gains (shipped in the package)."""
    return _packaged("recommended_gains.json")


def _packaged(name) -> Gains:
    ref = resources.files("jaxauv") / "data" / name
    with ref.open() as fh:
        return gains_from_dict(f"jaxauv/data/{name}", json.load(fh))


def gains_json(gains: Gains, path="gains") -> str:
    """The gains file's text; refuses non-finite gains."""
    d = gains.to_dict()
    for axis, body in d.items():
        for k, val in body.items():
            if not math.isfinite(val):
                raise ConfigError(f"{path}: {axis}.{k}: refusing to write non-finite gain {val}")
    return json.dumps(d, indent=2) + "\n"


def save_gains(gains: Gains, path) -> None:
    """Write gains JSON atomically (a temporary file, then a rename)."""
    atomic_write(path, gains_json(gains, path))


def atomic_write(path, data: str | bytes) -> None:
    """Write a file whole or not at all: a temporary file beside it, then a rename."""
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "wb") as fh:
        fh.write(data.encode() if isinstance(data, str) else data)
    os.replace(tmp, path)


CSV_COLUMNS = (["t_s", "x_m", "y_m", "z_m", "roll_deg", "pitch_deg", "yaw_deg", "u_mps", "v_mps", "w_mps",
                "p_dps", "q_dps", "r_dps"] + [f"Q{i}_lps" for i in range(1, 8)]
               + ["surge_sp_mps", "sway_sp_m", "heave_sp_m", "pitch_sp_deg", "yaw_sp_deg"])


def trajectory_table(traj) -> np.ndarray:
    """(N, len(CSV_COLUMNS)) array in file units (degrees, L/s)."""
    eta, nu = np.asarray(traj.eta, np.float64), np.asarray(traj.nu, np.float64)
    sp = np.asarray(traj.setpoint, np.float64)
    cols = [np.asarray(traj.t, np.float64)[:, None], eta[:, :3], np.degrees(eta[:, 3:]), nu[:, :3],
            np.degrees(nu[:, 3:]), np.asarray(traj.pump_flows, np.float64) * 1e3,
            sp[:, :3], np.degrees(sp[:, 3:])]
    return np.concatenate(cols, axis=1)


def trajectory_csv(traj) -> str:
    table = trajectory_table(traj)
    if not np.all(np.isfinite(table)):
        raise ValueError("trajectory has non-finite values; nothing written")
    lines = [",".join(CSV_COLUMNS)]
    lines += [",".join(f"{x:.9g}" for x in row) for row in table]
    return "\n".join(lines) + "\n"


def read_trajectory_csv(path) -> dict[str, np.ndarray]:
    """Columns of a ``trajectory.csv`` by name (file units); raises :class:`ConfigError`."""
    try:
        with open(path) as fh:
            header = fh.readline().strip().split(",")
            data = np.loadtxt(fh, delimiter=",", ndmin=2)
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except ValueError as exc:
        raise ConfigError(f"{path}: malformed CSV: {exc}") from None
    missing = [c for c in CSV_COLUMNS[:20] if c not in header]
    if missing:
        raise ConfigError(f"{path}: {missing[0]}: missing column")
    if data.shape[1] != len(header):
        raise ConfigError(f"{path}: rows have {data.shape[1]} fields, header has {len(header)}")
    if not np.all(np.isfinite(data)):
        raise ConfigError(f"{path}: non-finite value in the data")
    return {name: data[:, i] for i, name in enumerate(header)}


# ---------------------------------------------------------------- tuning files

_TUNING = {"tune": None, "steps": 300, "learning_rate": 0.05, "clip_norm": 1.0, "horizon_s": None,
           "seeds": [0], "robust_coefficient_sets": [], "robust_settle_factor": 2.0, "robust_overshoot_pct": 15.0,
           "aggregate": "mean", "cvar_alpha": 0.2, "margin": 0.85, "width": 1e-3, "effort_weight": 0.01,
           "tracking_weight": 1.0, "hold_weight": 0.01,
           "envelope_weight": 100.0, "hinge_weight": 0.0, "pump_weight": 0.0, "method": "lm", "gradient_window_s": 0.0, "check_every": 10, "stop_at_target": False}
_TARGET_KEYS = ("overshoot_pct", "settling_time_s", "rise_time_s", "settling_band_pct")
_SETPOINT_KEYS = ("surge_mps", "sway_m", "heave_m", "pitch_deg", "yaw_deg")


class TuningSpec(typing.NamedTuple):
    """What a tuning file asks for, parsed and checked (see :func:`load_tuning`)."""

    vehicle: Vehicle
    scenario: Scenario
    seed: int
    cases: list
    """[(name, Scenario, Targets)], the scenario's own timing; hard logic as the file says."""
    plants: list
    """[(name, Vehicle)]: the nominal vehicle first, then the robustness sets."""
    axes: tuple
    steps: int
    learning_rate: float
    clip_norm: float
    horizon_ticks: int
    gradient_window_ticks: int | None
    seeds: tuple
    loss: object
    """:class:`jaxauv.tune.LossConfig`."""
    robust_settle_factor: float
    robust_overshoot_pct: float
    check_every: int
    stop_at_target: bool
    method: str = "lm"
    """Search: lm (Levenberg-Marquardt), adam or cma."""


def _targets_table(path, where, body, min_clearance_default=0.0):
    if not isinstance(body, dict):
        raise ConfigError(f"{path}: [{where}]: expected a table of axes")
    clearance = min_clearance_default
    table = {}
    for axis, keys in body.items():
        if axis == "min_wall_clearance_m":
            clearance = _number(path, f"[{where}] min_wall_clearance_m", keys, nonnegative=True)
            continue
        if axis not in AXES:
            raise ConfigError(f"{path}: [{where}.{axis}]: unknown axis (known: {', '.join(AXES)})")
        if not isinstance(keys, dict):
            raise ConfigError(f"{path}: [{where}.{axis}]: expected a table of targets")
        for k, v in keys.items():
            if k not in _TARGET_KEYS:
                raise _unknown(path, f"{where}.{axis}", k, _TARGET_KEYS)
            table.setdefault(axis, {})[k] = _number(path, f"[{where}.{axis}] {k}", v, positive=True)
            if k == "settling_band_pct" and not table[axis][k] < 100:
                raise ConfigError(f"{path}: [{where}.{axis}] settling_band_pct: expected a band below 100 %, "
                                  f"got {table[axis][k]}")
    return table, clearance


def load_tuning(path) -> TuningSpec:
    """A tuning file: a scenario plus ``[targets.<axis>]``, ``[tuning]`` and optional ``[[cases]]``.

    Each ``[[cases]]`` entry is one command of the batch: ``name``, any of the
    ``[setpoint]`` keys (the rest default to ``[setpoint]``), optionally
    ``current_mps`` and its own ``[cases.targets.<axis>]`` (default: the file's
    ``[targets]``).  Without ``[[cases]]`` the batch has one case, the
    scenario's ``[setpoint]``.  Raises :class:`ConfigError`.
    """
    import dataclasses

    from .tune import LossConfig, Targets

    doc = read_toml(path)
    vehicle, scenario, seed = _scenario_and_seed(path, doc)
    t = doc.get("tuning", {})
    if not isinstance(t, dict):
        raise ConfigError(f"{path}: tuning: expected a [tuning] table")
    for k in t:
        if k not in _TUNING:
            raise _unknown(path, "tuning", k, _TUNING)
    t = {**_TUNING, **t}
    axes = t["tune"]
    if not isinstance(axes, list) or not axes or any(a not in AXES for a in axes):
        raise ConfigError(f"{path}: [tuning] tune: expected a list of axes from {', '.join(AXES)}, got {axes!r}")
    default_targets, clearance = _targets_table(path, "targets", doc.get("targets", {}))
    dtype = scenario.setpoint.dtype
    sp_doc = {**_SECTIONS["setpoint"], **doc.get("setpoint", {})}
    raw_cases = doc.get("cases", [{"name": "setpoint"}])
    if not isinstance(raw_cases, list) or not raw_cases:
        raise ConfigError(f"{path}: cases: expected [[cases]] tables")
    cases = []
    for i, c in enumerate(raw_cases):
        where = f"cases[{i}]"
        if not isinstance(c, dict):
            raise ConfigError(f"{path}: {where}: expected a table")
        for k in c:
            if k not in _SETPOINT_KEYS + ("name", "current_mps", "targets"):
                raise _unknown(path, where, k, _SETPOINT_KEYS + ("name", "current_mps", "targets"))
        vals = [_number(path, f"[{where}] {k}", c.get(k, sp_doc[k])) for k in _SETPOINT_KEYS]
        setpoint = vals[:3] + [math.radians(v) for v in vals[3:]]
        current = (np.asarray(scenario.current) if "current_mps" not in c
                   else _vector(path, f"[{where}] current_mps", c["current_mps"], 3))
        table, clr = ((default_targets, clearance) if "targets" not in c
                      else _targets_table(path, f"{where}.targets", c["targets"], clearance))
        if not table:
            raise ConfigError(f"{path}: [{where}] targets: no targets for this case (give [targets.<axis>])")
        scen = dataclasses.replace(scenario, setpoint=as_float(setpoint, dtype), current=as_float(current, dtype))
        cases.append((str(c.get("name", f"case{i}")), scen, Targets.from_dict(table, clr, dtype)))
    vdoc = {**_SECTIONS["vehicle"], **doc.get("vehicle", {})}
    plants = [(str(vdoc["coefficients"]), vehicle)]  # named as the file names the set
    sets = t["robust_coefficient_sets"]
    if not isinstance(sets, list) or any(n not in COEFFICIENT_SETS for n in sets):
        raise ConfigError(f"{path}: [tuning] robust_coefficient_sets: expected names from "
                          f"{', '.join(COEFFICIENT_SETS)}, got {sets!r}")
    for name in sets:
        plants.append((name, vehicle_from_table(path, {**vdoc, "coefficients": name})))
    seeds = t["seeds"]
    if not isinstance(seeds, list) or not seeds:
        raise ConfigError(f"{path}: [tuning] seeds: expected a list of non-negative integers, got {seeds!r}")
    seeds = [_count(path, f"[tuning] seeds[{i}]", x, minimum=0) for i, x in enumerate(seeds)]
    period = float(np.asarray(scenario.control_period))
    horizon = scenario.duration if t["horizon_s"] is None else _number(path, "[tuning] horizon_s", t["horizon_s"],
                                                                        positive=True)
    horizon_ticks = max(1, int(round(float(horizon) / period)))
    window = _number(path, "[tuning] gradient_window_s", t["gradient_window_s"], nonnegative=True)
    num = lambda k, **kw: _number(path, f"[tuning] {k}", t[k], **kw)  # noqa: E731
    try:
        loss = LossConfig(width=num("width", positive=True), margin=num("margin", positive=True),
                          effort_weight=num("effort_weight", nonnegative=True),
                          tracking_weight=num("tracking_weight", nonnegative=True),
                          hold_weight=num("hold_weight", nonnegative=True),
                          envelope_weight=num("envelope_weight", nonnegative=True),
                          hinge_weight=num("hinge_weight", nonnegative=True),
                          pump_weight=num("pump_weight", nonnegative=True),
                          aggregate=t["aggregate"], cvar_alpha=num("cvar_alpha", positive=True))
    except ValueError as exc:
        raise ConfigError(f"{path}: [tuning] {str(exc).removeprefix('tuning.')}") from None
    return TuningSpec(
        vehicle=vehicle, scenario=scenario, seed=seed, cases=cases, plants=plants, axes=tuple(axes),
        steps=_count(path, "[tuning] steps", t["steps"]), learning_rate=num("learning_rate", positive=True),
        clip_norm=num("clip_norm", positive=True), horizon_ticks=horizon_ticks,
        gradient_window_ticks=int(round(window / period)) or None, seeds=tuple(seeds), loss=loss,
        robust_settle_factor=num("robust_settle_factor", positive=True),
        robust_overshoot_pct=num("robust_overshoot_pct", positive=True),
        check_every=_count(path, "[tuning] check_every", t["check_every"]),
        stop_at_target=_bool(path, "[tuning] stop_at_target", t["stop_at_target"]),
        method=_method(path, t["method"]))


TUNE_METHODS = ("lm", "adam", "cma")


def _method(path, value):
    if value not in TUNE_METHODS:
        raise ConfigError(f"{path}: [tuning] method: expected one of {', '.join(TUNE_METHODS)}, got {value!r}")
    return value
