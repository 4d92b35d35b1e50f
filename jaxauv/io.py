"""Files at the boundary: scenario TOML, gains JSON, trajectory CSV.

These formats are a public interface.  Every key carries its unit; unknown
keys are errors; every error is a :class:`ConfigError` whose one-line message
names the file and the key.
"""

from __future__ import annotations

import json
import math
import tomllib
import typing
from importlib import resources

import numpy as np

from ._atomic import atomic_write  # noqa: F401  (re-exported: io.atomic_write)
from ._util import as_float, decimal_period
from .integrator import RK4_STABLE  # noqa: F401  (io.RK4_STABLE: the limit the file checks name)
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
    "environment": {"current_mps": [0.0, 0.0, 0.0], "pipe_diameter_m": 0.8},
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
                   "anti_windup": True, "derivative_on_measurement": True, "output_limit": 1.0,
                   "command_filter_s": None, "derivative_from_rate": False,
                   "hold_band": None, "hold_release_band": None, "hold_dwell_s": None,
                   "hold_command_filter_s": None, "hold_gain_scale": None, "hold_error_filter_s": None},
}
#: Plausibility bounds [file units], inclusive: a value outside is a typo or a unit slip, refused naming its key.
#: A small in-pipe AUV: 0.1-1000 kg, 0.1-20 m long, in water (900-1100 kg/m^3), a pipe at most
#: PIPE_LENGTHS vehicle lengths across (wider is open water, where the sonar triangulation means
#: nothing), currents up to 2 m/s (ten times the vehicle's full surge speed), runs up to a day.
PLAUSIBLE = {("vehicle", "mass_kg"): (0.1, 1000.0), ("vehicle", "length_m"): (0.1, 20.0),
             ("vehicle", "frontal_area_m2"): (1e-4, 10.0), ("vehicle", "volume_m3"): (1e-5, 100.0),
             ("vehicle", "rho_kgpm3"): (900.0, 1100.0), ("vehicle", "buoyancy_ratio"): (0.5, 2.0),
             ("vehicle", "bg_m"): (0.0, 1.0), ("vehicle", "pump_max_flow_lps"): (1e-4, 10.0),
             ("vehicle", "pump_time_constant_s"): (1e-3, 60.0),
             ("environment", "current_mps"): (-2.0, 2.0), ("setpoint", "surge_mps"): (-2.0, 2.0),
             ("simulation", "duration_s"): (0.0, 86400.0),
             ("simulation", "dt_s"): (1e-5, 1.0), ("simulation", "control_period_s"): (1e-4, 10.0)}
PIPE_LENGTHS = 4.0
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


_F32_MAX = float(np.finfo(np.float32).max)


def _number(path, where, value, *, positive=False, nonnegative=False):
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{path}: {where}: expected a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ConfigError(f"{path}: {where}: must be finite, got {value}")
    if abs(value) > _F32_MAX:  # it would reach the run (and the firmware) as an infinity
        raise ConfigError(f"{path}: {where}: {value:g} overflows float32, the run's float type (largest {_F32_MAX:.4g})")
    if positive and value <= 0:
        raise ConfigError(f"{path}: {where}: must be > 0, got {value}")
    if nonnegative and value < 0:
        raise ConfigError(f"{path}: {where}: must be >= 0, got {value}")
    return value


def _plausible(path, section, key, value):
    """``value`` (a number or a list) checked against :data:`PLAUSIBLE`; returns it.  A tuning file's
    ``cases[i]`` takes the bounds of the scenario section its key belongs to."""
    lo, hi = PLAUSIBLE[(section if not section.startswith("cases[") else
                        "setpoint" if key == "surge_mps" else "environment", key)]
    for x in (value if isinstance(value, list) else [value]):
        if not lo <= x <= hi:
            raise ConfigError(f"{path}: [{section}] {key}: {x:g} is implausible (expected {lo:g} to {hi:g}; "
                              f"the README's Scenario TOML lists the bounds)")
    return value


def _vector(path, where, value, n):
    if not isinstance(value, list) or len(value) != n:
        raise ConfigError(f"{path}: {where}: expected a list of {n} numbers, got {value!r}")
    return [_number(path, f"{where}[{i}]", x) for i, x in enumerate(value)]


def read_text(path) -> str:
    """A UTF-8 text file's contents; every way it cannot be read is a one-line :class:`ConfigError`
    (a directory, no permission or a binary file would otherwise surface as a traceback)."""
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, not a file") from None
    except OSError as exc:  # permissions, a broken link, ...
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not a UTF-8 text file (byte {exc.start}: {data[exc.start:exc.start + 1]!r}); "
                          f"is it the right file?") from None


def read_toml(path) -> dict:
    try:
        return tomllib.loads(read_text(path))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: malformed TOML: {exc}") from None


def _not_empty(path, doc, hint):
    if not doc:
        raise ConfigError(f"{path}: no sections; {hint}")
    return doc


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
    for (section, key) in PLAUSIBLE:
        if section == "vehicle" and isinstance(v.get(key), (int, float)) and not isinstance(v[key], bool):
            _plausible(path, "vehicle", key, _number(path, f"[vehicle] {key}", v[key]))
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


def _drift(path, value):
    """``[sensors] imu_drift_deg_per_sqrt_s``: three random-walk intensities, each >= 0."""
    where = "[sensors] imu_drift_deg_per_sqrt_s"
    drift = _vector(path, where, value, 3)
    if min(drift) < 0:
        raise ConfigError(f"{path}: {where}: a random-walk intensity must be >= 0, got {drift}")
    return drift


def sensors_from_table(path, t: dict, period: float, pipe_diameter: float, hull_radius: float | None,
                       given=frozenset()):
    """A :class:`~jaxauv.sensors.Sensors` from a [sensors] table, or None when disabled; and the seed.

    ``hull_radius`` [m] places the sonars on the hull (None: :func:`~jaxauv.sensors.make_sensors`'
    nominal 0.05 m).  ``given`` holds the [sensors] keys the file wrote, so an error that a default
    causes names the key the user gave (the pipe) rather than one they never wrote.
    """
    from .imu import IMU, paper_imu
    from .sensors import ESTIMATORS, make_sensors

    enabled = _bool(path, "[sensors] enabled", t["enabled"])
    seed = _count(path, "[sensors] seed", t["seed"], minimum=0)
    if seed >= 2**32:
        raise ConfigError(f"{path}: [sensors] seed: expected an integer below 2**32, got {seed}")
    # checked with the chain off too: a typo must not wait until the user turns the chain back on
    if t["estimator"] not in ESTIMATORS:
        raise ConfigError(f"{path}: [sensors] estimator: {t['estimator']!r} is not one of {', '.join(ESTIMATORS)}")
    if not enabled:
        return None, seed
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
                              [math.radians(x) for x in _drift(path, t["imu_drift_deg_per_sqrt_s"])]),
              period=period, quantise=base.quantise,
              reset_samples=_count(path, "[sensors] imu_reset_samples", t["imu_reset_samples"]))
    if num("sonar_max_range_m", positive=True) <= pipe_diameter:
        if "sonar_max_range_m" in given:
            raise ConfigError(f"{path}: [sensors] sonar_max_range_m: {t['sonar_max_range_m']} m does not reach "
                              f"across the {pipe_diameter:g} m pipe")
        raise ConfigError(f"{path}: [environment] pipe_diameter_m: {pipe_diameter:g} m is wider than the sonars "
                          f"reach ({t['sonar_max_range_m']} m, the default [sensors] sonar_max_range_m); "
                          f"give a longer range or a smaller pipe")
    for k in ("sonar_dropout", "sonar_spike_rate"):
        if not 0.0 <= num(k) <= 1.0:
            raise ConfigError(f"{path}: [sensors] {k}: a probability must be in [0, 1], got {t[k]}")
    radius = {} if hull_radius is None else {"hull_radius": hull_radius}
    sensors = make_sensors(
        **radius, period=period, seed=seed, range_noise=num("sonar_noise_m", nonnegative=True),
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
    timing = {}
    for key in ("duration_s", "dt_s", "control_period_s"):
        timing[key] = _plausible(path, "simulation", key,
                                 _number(path, f"[simulation] {key}", sim[key], positive=True))
    duration, dt, period = timing["duration_s"], timing["dt_s"], timing["control_period_s"]
    ratio = period / dt
    if ratio < 1 or abs(ratio - round(ratio)) > 1e-6:
        raise ConfigError(f"{path}: [simulation] control_period_s: {period} s is not a whole multiple of "
                          f"dt_s = {dt} s")
    if duration < period:
        raise ConfigError(f"{path}: [simulation] duration_s: {duration} s is shorter than one control period")
    tau = float(np.asarray(vehicle.pumps.time_constant))
    if dt > RK4_STABLE * tau:
        key = "pump_time_constant_s" if "pump_time_constant_s" in doc.get("vehicle", {}) else None
        raise ConfigError(f"{path}: {'[vehicle] pump_time_constant_s' if key else '[simulation] dt_s'}: the "
                          f"{tau:g} s pump lag needs dt_s <= {RK4_STABLE * tau:.3g} s (RK4 is unstable beyond "
                          f"dt = {RK4_STABLE:g} time constants; dt_s is {dt:g} s)")
    ini, sp, c = s["initial"], s["setpoint"], s["controller"]
    eta0 = [_number(path, f"[initial] {k}", ini[k]) for k in ("x_m", "y_m", "z_m")]
    eta0 += [math.radians(_number(path, f"[initial] {k}", ini[k])) for k in ("roll_deg", "pitch_deg", "yaw_deg")]
    setpoint = [_plausible(path, "setpoint", "surge_mps", _number(path, "[setpoint] surge_mps", sp["surge_mps"])),
                _number(path, "[setpoint] sway_m", sp["sway_m"]),
                _number(path, "[setpoint] heave_m", sp["heave_m"]),
                math.radians(_number(path, "[setpoint] pitch_deg", sp["pitch_deg"])),
                math.radians(_number(path, "[setpoint] yaw_deg", sp["yaw_deg"]))]
    _pitch_ok(path, "[setpoint]", setpoint[3])
    _pitch_ok(path, "[initial]", eta0[4])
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
    length = float(vehicle.length)
    if diameter > PIPE_LENGTHS * length:
        raise ConfigError(f"{path}: [environment] pipe_diameter_m: {diameter:g} m is implausible for a "
                          f"{length:g} m vehicle in a pipe (at most {PIPE_LENGTHS:g} vehicle lengths, "
                          f"{PIPE_LENGTHS * length:g} m)")
    current = _plausible(path, "environment", "current_mps",
                         _vector(path, "[environment] current_mps", s["environment"]["current_mps"], 3))
    # The sonars sit on the hull.  The paper's frontal area 0.007854 m^2 is pi (0.05 m)^2 rounded to four
    # digits, so sqrt(A_f / pi) would put them at 0.0500000585 m, not on the drawing's 0.05 m ring that
    # make_sensors() uses: only a file that gives its own frontal area moves them (radius in float64).
    given = {sec: set(body) for sec, body in doc.items() if isinstance(body, dict)}
    hull_radius = (math.sqrt(float(s["vehicle"]["frontal_area_m2"]) / math.pi)
                   if "frontal_area_m2" in given.get("vehicle", ()) else None)
    sensors, seed = sensors_from_table(path, s["sensors"], period, diameter, hull_radius,
                                       frozenset(given.get("sensors", ())))
    _check_poses(path, setpoint, eta0, diameter, vehicle)
    scenario = make_scenario(
        setpoint, current=current,
        pipe_diameter=diameter, sensors=sensors, vehicle=vehicle,
        eta0=eta0, duration=duration, dt=dt, control_period=period, logic=c["logic"], mixer=c["mixer"],
        actuation=c["actuation"],
        smoothing=_number(path, "[controller] smoothing", c["smoothing"], positive=True),
        output_limit=_number(path, "[controller] output_limit", c["output_limit"], positive=True),
        form=c["form"], anti_windup=c["anti_windup"],
        derivative_on_measurement=c["derivative_on_measurement"],
        command_filter=_command_filter(path, c["command_filter_s"]),
        derivative_from_rate=_derivative_from_rate(path, c, sensors),
        hold=_hold(path, c, period),
    )
    return vehicle, scenario, seed


def _pitch_ok(path, where, pitch):
    """Pitch [rad] inside +-90 deg: the Euler-angle kinematics are singular there, and a pitch beyond it
    is the same attitude as one inside with roll and yaw turned half a turn (no setpoint of this model)."""
    if not abs(pitch) < math.pi / 2:
        raise ConfigError(f"{path}: {where} pitch_deg: {math.degrees(pitch):g} deg is at or beyond +-90 deg, where "
                          f"the Euler angles are singular (give a pitch between -90 and 90 deg)")


def _derivative_from_rate(path, c, sensors):
    """``[controller] derivative_from_rate``: false (default), true (sway, heave, pitch, yaw), or axis names."""
    from .controller import RATE_AXES, rate_axes

    where = "[controller] derivative_from_rate"
    value = c["derivative_from_rate"]
    if not isinstance(value, (bool, list)) or (isinstance(value, list)
                                               and not all(isinstance(v, str) for v in value)):
        raise ConfigError(f"{path}: {where}: expected true, false or a list of axis names, got {value!r}")
    bad = [v for v in value if v not in RATE_AXES] if isinstance(value, list) else []
    if bad:
        raise ConfigError(f"{path}: {where}: {bad} has no measured rate; choose from {', '.join(RATE_AXES)}")
    mask = rate_axes(value)
    if any(mask) and not c["derivative_on_measurement"]:
        raise ConfigError(f"{path}: {where}: needs [controller] derivative_on_measurement = true")
    lateral = mask[1] or mask[2]
    if lateral and sensors is not None and sensors.estimator != "kalman":
        raise ConfigError(f"{path}: {where}: sway and heave rates come from the Kalman velocity; "
                          f"[sensors] estimator is {sensors.estimator!r}")
    return mask


#: ``[controller] hold_band`` / ``hold_release_band`` keys, AXES order, in the setpoint's units
HOLD_BAND_KEYS = ("surge_mps", "sway_m", "heave_m", "pitch_deg", "yaw_deg")


def _hold_band(path, key, value):
    """An inline table of |error| bands in HOLD_BAND_KEYS (absent axes 0) -> (5,) SI list."""
    where = f"[controller] {key}"
    if not isinstance(value, dict) or not value:
        raise ConfigError(f"{path}: {where}: expected a table of bands like {{sway_m = 0.002, yaw_deg = 0.08}} "
                          f"(keys {', '.join(HOLD_BAND_KEYS)}), got {value!r}")
    for k in value:
        if k not in HOLD_BAND_KEYS:
            raise ConfigError(f"{path}: {where}.{k}: unknown key (known: {', '.join(HOLD_BAND_KEYS)})")
    out = [_number(path, f"{where}.{k}", value.get(k, 0.0), nonnegative=True) for k in HOLD_BAND_KEYS]
    return [math.radians(x) if k.endswith("_deg") else x for k, x in zip(HOLD_BAND_KEYS, out)]


def _one_or_five(path, key, value, lo, hi, lo_open=False):
    where = f"[controller] {key}"
    vals = _vector(path, where, value, 5) if isinstance(value, list) else [_number(path, where, value)]
    for x in vals:
        if not (lo < x if lo_open else lo <= x) or not x <= hi:
            raise ConfigError(f"{path}: {where}: {x:g} is outside {'(' if lo_open else '['}{lo:g}, {hi:g}]")
    return vals if len(vals) == 5 else vals[0]


def _hold(path, c, period):
    """``[controller] hold_*``: the hold mode (:class:`jaxauv.controller.HoldMode`), None when no key is set."""
    from .controller import make_hold

    keys = ("hold_band", "hold_release_band", "hold_dwell_s", "hold_command_filter_s", "hold_gain_scale",
            "hold_error_filter_s")
    if all(c[k] is None for k in keys):
        return None
    if c["hold_band"] is None:
        given = next(k for k in keys if c[k] is not None)
        raise ConfigError(f"{path}: [controller] {given}: needs [controller] hold_band (the bands that enter hold)")
    band = _hold_band(path, "hold_band", c["hold_band"])
    release = [2.0 * b for b in band] if c["hold_release_band"] is None else \
        _hold_band(path, "hold_release_band", c["hold_release_band"])
    for k, b, r in zip(HOLD_BAND_KEYS, band, release):
        if r < b:
            raise ConfigError(f"{path}: [controller] hold_release_band.{k}: must be >= hold_band.{k} (hysteresis)")
    # a dwell over a minute would never hold in any run this tool makes: a unit slip (ms?)
    dwell = _one_or_five(path, "hold_dwell_s", 2.0 if c["hold_dwell_s"] is None else c["hold_dwell_s"], period, 60.0)
    tau = _one_or_five(path, "hold_command_filter_s",
                       0.0 if c["hold_command_filter_s"] is None else c["hold_command_filter_s"], 0.0, 60.0)
    scale = _one_or_five(path, "hold_gain_scale", 1.0 if c["hold_gain_scale"] is None else c["hold_gain_scale"],
                         0.0, 1.0, lo_open=True)
    error_tau = _one_or_five(path, "hold_error_filter_s",
                             0.0 if c["hold_error_filter_s"] is None else c["hold_error_filter_s"], 0.0, 60.0)
    return make_hold(band, release, dwell, tau, scale, error_tau)


def _command_filter(path, value):
    """``[controller] command_filter_s``: absent (no filter), one time constant, or five in AXES order."""
    if value is None:
        return None
    where = "[controller] command_filter_s"
    taus = _vector(path, where, value, 5) if isinstance(value, list) else [_number(path, where, value)]
    for tau in taus:
        # beyond a minute the axis would hardly respond in any run this tool makes: a unit slip (ms?)
        if not 0.0 <= tau <= 60.0:
            raise ConfigError(f"{path}: {where}: {tau:g} s is outside 0 to 60 s")
    return taus if len(taus) == 5 else taus[0]


def _check_poses(path, setpoint, eta0, diameter, vehicle, where=None):
    """ConfigError naming the file and the keys for a pose the hull cannot take in the pipe."""
    from .simulate import check_poses

    try:
        check_poses(setpoint, eta0, diameter, vehicle, where=where)
    except ValueError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def load_scenario(path) -> tuple[Vehicle, Scenario]:
    """``vehicle, scenario = load_scenario("S.toml")``; raises :class:`ConfigError`.

    The file's ``[sensors] seed`` travels on ``scenario.sensors.seed``:
    ``simulate(vehicle, gains, scenario)`` draws its noise from it, as the CLI does.
    An empty file is refused (it is almost always the wrong file, not a wish for the defaults).
    """
    return scenario_from_doc(path, _not_empty(path, read_toml(path), EMPTY_SCENARIO_HINT))


#: What an empty scenario file's error suggests.
EMPTY_SCENARIO_HINT = "to run the built-in scenario, leave out --scenario"


def load_scenario_with_seed(path):
    """``vehicle, scenario, seed``: :func:`load_scenario` and the file's ``[sensors] seed`` (also on
    ``scenario.sensors.seed``); kept for callers written before the seed travelled with the scenario."""
    return _scenario_and_seed(path, _not_empty(path, read_toml(path), EMPTY_SCENARIO_HINT))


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
            if key == "N" and np.float32(table[axis][key]) == 0:  # the run would see N = 0
                raise ConfigError(f"{path}: {axis}.N: {table[axis][key]:g} underflows float32, the run's float "
                                  f"type, to 0 (N must be > 0)")
    return Gains.from_dict(table)


def load_gains(path) -> Gains:
    """Gains from a JSON file ``{"surge": {"P":..,"I":..,"D":..,"N":..}, ...}``."""
    text = read_text(path)
    if not text.strip():
        raise ConfigError(f"{path}: empty file; to use the recommended gains, leave out --gains")
    try:
        doc = json.loads(text, parse_constant=_reject_constant)
    except ValueError as exc:  # JSONDecodeError, or NaN/Infinity literals
        raise ConfigError(f"{path}: malformed JSON or non-finite number: {exc}") from None
    if doc == {}:
        raise ConfigError(f"{path}: no axes; to use the recommended gains, leave out --gains")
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


def shortest(x, dtype=np.float32) -> str:
    """The shortest decimal text that reads back to ``x`` in ``dtype`` (the run's float type).

    ``shortest(np.float32(0.1))`` is ``'0.1'``, not ``'0.10000000149'``: a float32
    run's numbers are written with the digits float32 holds, no more.
    """
    return str(np.asarray(x, dtype)[()].item() if np.dtype(dtype) == np.float64 else np.asarray(x, dtype)[()])


def json_numbers(obj, dtype=np.float32):
    """``obj`` with every float replaced by the float whose repr is :func:`shortest` in ``dtype``."""
    if isinstance(obj, dict):
        return {k: json_numbers(v, dtype) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_numbers(v, dtype) for v in obj]
    if isinstance(obj, (float, np.floating)) and math.isfinite(float(obj)):
        return float(shortest(obj, dtype))
    return obj


def json_text(obj, dtype=np.float32) -> str:
    """Indented JSON of ``obj``, numbers as :func:`json_numbers`; refuses NaN and infinities."""
    return json.dumps(json_numbers(obj, dtype), indent=2, allow_nan=False) + "\n"


def gains_json(gains: Gains, path="gains") -> str:
    """The gains file's text (numbers at the gains' own precision); refuses non-finite gains."""
    d = gains.to_dict()
    for axis, body in d.items():
        for k, val in body.items():
            if not math.isfinite(val):
                raise ConfigError(f"{path}: {axis}.{k}: refusing to write non-finite gain {val}")
    return json_text(d, np.asarray(gains.P).dtype)


def save_gains(gains: Gains, path) -> None:
    """Write gains JSON atomically (a temporary file, then a rename)."""
    atomic_write(path, gains_json(gains, path))


CSV_COLUMNS = (["t_s", "x_m", "y_m", "z_m", "roll_deg", "pitch_deg", "yaw_deg", "u_mps", "v_mps", "w_mps",
                "p_dps", "q_dps", "r_dps"] + [f"Q{i}_lps" for i in range(1, 8)]
               + ["surge_sp_mps", "sway_sp_m", "heave_sp_m", "pitch_sp_deg", "yaw_sp_deg"]
               + ["meas_surge_mps", "meas_sway_m", "meas_heave_m", "meas_pitch_deg", "meas_yaw_deg"]
               + ["wall_force_n"])
#: The columns every trajectory.csv has had; later ones (the measurements) are optional when reading.
REQUIRED_COLUMNS = CSV_COLUMNS[:20]


def trajectory_table(traj) -> np.ndarray:
    """(N, len(CSV_COLUMNS) - 1) array in file units (degrees, L/s), every column but ``t_s``."""
    eta, nu = np.asarray(traj.eta, np.float64), np.asarray(traj.nu, np.float64)
    sp = np.asarray(traj.setpoint, np.float64)
    meas = np.asarray(traj.measurement, np.float64)
    cols = [eta[:, :3], np.degrees(eta[:, 3:]), nu[:, :3],
            np.degrees(nu[:, 3:]), np.asarray(traj.pump_flows, np.float64) * 1e3,
            sp[:, :3], np.degrees(sp[:, 3:]), meas[:, :3], np.degrees(meas[:, 3:]),
            np.asarray(traj.contact_force, np.float64).reshape(-1, 1)]
    return np.concatenate(cols, axis=1)


def tick_times(ticks: int, period, dtype=np.float32) -> list[str]:
    """``t_s`` of each tick as text: k * Ts in exact decimal arithmetic.

    Ts is the shortest decimal within a few ulps of the run's control period
    (0.1 for a float32 0.099999994), so row k says ``k * 0.1`` exactly
    (``0.3``, ``12.7``), never float32's accumulated ``0.0999984``.
    """
    import decimal

    ts = decimal.Decimal(decimal_period(period, dtype))
    return [str(k * ts) for k in range(ticks)]


def trajectory_csv(traj, scenario: Scenario | None = None) -> str:
    """The ``trajectory.csv`` text: header comments (the run's current and sensing), header, one row per tick.

    Numbers are the shortest text that round-trips the run's float type.  With
    ``scenario`` the header records ``# current_mps = [x, y, z]`` and
    ``# sensors = true|false`` (whether the ``meas_*`` columns come from the
    sensor chain or are the true state), which ``jaxauv identify`` reads.
    """
    table = trajectory_table(traj)
    if not np.all(np.isfinite(table)):
        raise ValueError("trajectory has non-finite values; nothing written")
    dtype = np.asarray(traj.eta).dtype
    lines = []
    if scenario is not None:
        current = ", ".join(shortest(c, dtype) for c in np.asarray(scenario.current))
        lines += [f"# current_mps = [{current}]", f"# sensors = {str(scenario.sensors is not None).lower()}"]
    lines.append(",".join(CSV_COLUMNS))
    period = np.asarray(traj.t[1] - traj.t[0]) if scenario is None else np.asarray(scenario.control_period)
    times = tick_times(table.shape[0], period, dtype)
    text = table.astype(dtype).astype(str)  # numpy's str of a float is its shortest round-trip text
    lines += [t + "," + ",".join(row) for t, row in zip(times, text)]
    return "\n".join(lines) + "\n"


def read_trajectory_csv(path) -> dict[str, np.ndarray]:
    """Columns of a ``trajectory.csv`` by name (file units); raises :class:`ConfigError`.

    Leading ``# key = value`` lines are the log's metadata: a ``current_mps``
    line comes back as the key ``"current_mps"`` (a (3,) array) beside the columns, and
    ``"first_row"`` is the file line of the first data row (so later checks can name rows).
    Errors name the file, the row (line number in the file) and the column.
    """
    meta, header, rows, first = {}, None, [], 0
    lines = read_text(path).splitlines()
    for number, line in enumerate(lines, start=1):
        if header is None and line.startswith("#"):
            key, _, value = line[1:].partition("=")
            meta[key.strip()] = value.strip()
        elif header is None:
            header, first = [c.strip() for c in line.split(",")], number + 1
        elif line.strip():
            rows.append((number, line.split(",")))
    if header is None:
        raise ConfigError(f"{path}: no header row")
    if len(header) == 1:
        sep = next((c for c in (";", "\t", " ") if c in header[0].strip()), None)
        if sep is not None:
            raise ConfigError(f"{path}: row {first - 1}: columns separated by {sep!r}; a trajectory.csv separates "
                              f"them by ','")
    seen = set()
    for name in header:
        if name in seen:  # the later column would silently replace the earlier one
            raise ConfigError(f"{path}: {name}: column appears twice in the header")
        seen.add(name)
    data = np.empty((len(rows), len(header)))
    for i, (number, fields) in enumerate(rows):
        if len(fields) != len(header):
            raise ConfigError(f"{path}: row {number}: {len(fields)} fields, header has {len(header)}")
        for j, field in enumerate(fields):
            try:
                data[i, j] = float(field)
            except ValueError:
                raise ConfigError(f"{path}: row {number}: {header[j]}: not a number: {field!r}") from None
            if not math.isfinite(data[i, j]):
                raise ConfigError(f"{path}: row {number}: {header[j]}: non-finite value {field.strip()}")
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        raise ConfigError(f"{path}: {missing[0]}: missing column")
    out = {name: data[:, i] for i, name in enumerate(header)}
    out["first_row"] = first  # file line of the first data row, so later checks can name rows
    if "current_mps" in meta:
        try:
            current = json.loads(meta["current_mps"])
            out["current_mps"] = np.asarray(_vector(path, "# current_mps", current, 3), np.float64)
        except (ValueError, ConfigError):
            raise ConfigError(f"{path}: # current_mps: expected [x, y, z] in m/s, got {meta['current_mps']!r}") from None
    return out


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


def merge_targets(defaults: dict, own: dict, clearance: float):
    """A case's targets: the file's ``[targets.<axis>]`` with the case's own keys laid over them.

    Per axis and per key: ``[cases.targets.yaw] overshoot_pct`` replaces only the
    yaw overshoot target; every other axis and key keeps the file-level default.
    ``clearance`` [m] is the case's wall-clearance target (its own, else the file's).
    """
    table = {axis: dict(keys) for axis, keys in defaults.items()}
    for axis, keys in own.items():
        table.setdefault(axis, {}).update(keys)
    return table, clearance


def load_tuning(path) -> TuningSpec:
    """A tuning file: a scenario plus ``[targets.<axis>]``, ``[tuning]`` and optional ``[[cases]]``.

    Each ``[[cases]]`` entry is one command of the batch: ``name``, any of the
    ``[setpoint]`` keys (the rest default to ``[setpoint]``), optionally
    ``current_mps`` and its own ``[cases.targets.<axis>]``, laid key by key over
    the file's ``[targets]`` (:func:`merge_targets`).  Without ``[[cases]]`` the batch has one case, the
    scenario's ``[setpoint]``.  Raises :class:`ConfigError`.
    """
    import dataclasses

    from .tune import LossConfig, Targets

    doc = _not_empty(path, read_toml(path), "a tuning file needs at least [tuning] tune = [axes] and "
                     "[targets.<axis>] (see the README's Tuning TOML)")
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
        _plausible(path, where, "surge_mps", vals[0])
        setpoint = vals[:3] + [math.radians(v) for v in vals[3:]]
        _pitch_ok(path, f"[{where}]", setpoint[3])
        current = (np.asarray(scenario.current) if "current_mps" not in c else  # the [environment] bounds too
                   _plausible(path, where, "current_mps", _vector(path, f"[{where}] current_mps", c["current_mps"], 3)))
        table, clr = merge_targets(default_targets,
                                   *(_targets_table(path, f"{where}.targets", c["targets"], clearance)
                                     if "targets" in c else ({}, clearance)))
        if not table:
            raise ConfigError(f"{path}: [{where}] targets: no targets for this case (give [targets.<axis>])")
        _check_poses(path, setpoint, None, scenario.pipe.diameter, vehicle, where=f"[{where}]")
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
