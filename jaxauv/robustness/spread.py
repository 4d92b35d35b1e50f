"""The uncertainty file: what is not known, as distributions over scenario-file keys.

Each uncertain quantity is a TOML table named after the scenario-file key it
perturbs, in that key's unit::

    [vehicle.Y_vv]                    # kg/m, either sign as in the scenario file
    distribution = "uniform"
    low = 20.57
    high = 55.7

    [environment.current_mps]         # an array key: arrays of parameters
    distribution = "normal"
    mean = [-0.05, 0.0, 0.0]
    std = [0.01, 0.005, 0.005]

    [vehicle.X_uu]                    # +-20 % around the scenario's own value
    distribution = "uniform"
    percent = 20

Distributions: ``uniform`` (``low``/``high`` or ``percent``), ``normal``
(``mean``/``std`` or ``percent``, the std as a percentage of the scenario's
value), ``log_uniform`` (``low``/``high``, both > 0), ``choice``
(``values``: a list of numbers, or of arrays for an array key) and, for
``pumps.stuck_off`` only, ``bernoulli`` (``probability``).  A scalar
parameter of an array key applies to every element, each drawn on its own.

Quantities that have no scenario key (documented names of their own):

* ``pumps.gain`` (7,) delivered / commanded flow of each pump [-] (degradation);
* ``pumps.stuck_off`` (7,) bernoulli: the pump delivers nothing;
* ``environment.turbulence_intensity_mps`` (scalar or 3,) stationary std of an
  Ornstein-Uhlenbeck current added to ``current_mps`` [m/s];
* ``environment.turbulence_time_scale_s`` its correlation time [s] (default
  5 s when only the intensity is given).

Two further tables: ``[design]`` (``method = "sobol" | "lhs" | "random"``,
``seed``, ``sobol_indices``) and ``[failure]`` (``settling_time_s``: a stepped
axis not settled by then is a failure, default the end of the record;
``settling_band_pct``: the settling band, % of the step, default 2 as
``jaxauv evaluate``; ``min_wall_clearance_m``: clearance at or below it is
wall contact, default 0).

Every error is a one-line :class:`~jaxauv.io.ConfigError` naming the file and
the key.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math

import numpy as np

from ..io import PLAUSIBLE, ConfigError, _SECTIONS, read_toml
from ..vehicle import TABLE_II_NAMES

DISTRIBUTIONS = ("uniform", "normal", "log_uniform", "choice", "bernoulli")
DESIGNS = ("sobol", "lhs", "random")

# key -> (shape, unit label).  Only what the rollout can perturb per sample
# without changing the controller's design (see docs/model.md, robustness).
KEYS: dict[str, tuple[tuple, str]] = {
    **{f"vehicle.{n}": ((), u) for n, u in TABLE_II_NAMES.items()},
    "vehicle.mass_kg": ((), "kg"), "vehicle.inertia_kgm2": ((3,), "kg m^2"), "vehicle.bg_m": ((), "m"),
    "vehicle.buoyancy_ratio": ((), "-"), "vehicle.rho_kgpm3": ((), "kg/m^3"), "vehicle.A_1_m2": ((), "m^2"),
    "vehicle.A_7_m2": ((), "m^2"), "vehicle.L_J_m": ((), "m"), "vehicle.pump_time_constant_s": ((), "s"),
    "environment.current_mps": ((3,), "m/s"), "environment.turbulence_intensity_mps": ((3,), "m/s"),
    "environment.turbulence_time_scale_s": ((), "s"),
    "pumps.gain": ((7,), "-"), "pumps.stuck_off": ((7,), "-"),
    "sensors.sonar_noise_m": ((), "m"), "sensors.sonar_dropout": ((), "-"), "sensors.sonar_spike_rate": ((), "-"),
    "sensors.sound_speed_ratio": ((), "-"), "sensors.surge_noise_mps": ((), "m/s"),
    "sensors.imu_attitude_noise_deg": ((), "deg"), "sensors.imu_rate_noise_dps": ((), "deg/s"),
    "sensors.imu_accel_noise_mps2": ((), "m/s^2"), "sensors.imu_attitude_bias_deg": ((3,), "deg"),
    "sensors.mount_offsets_m": ((3, 3), "m"), "sensors.angle_errors_deg": ((3,), "deg"),
    **{f"initial.{k}": ((), k.rsplit("_", 1)[1]) for k in _SECTIONS["initial"]},
}
#: Values that must be > 0 / >= 0 / inside [0, 1] (checked on the distribution's support).
_POSITIVE = {"vehicle.mass_kg", "vehicle.inertia_kgm2", "vehicle.rho_kgpm3", "vehicle.A_1_m2", "vehicle.A_7_m2",
             "vehicle.L_J_m", "vehicle.pump_time_constant_s", "vehicle.buoyancy_ratio",
             "environment.turbulence_time_scale_s", "sensors.sound_speed_ratio"}
_NONNEGATIVE = {"vehicle.bg_m", "pumps.gain", "environment.turbulence_intensity_mps", "sensors.sonar_noise_m",
                "sensors.surge_noise_mps", "sensors.imu_attitude_noise_deg", "sensors.imu_rate_noise_dps",
                "sensors.imu_accel_noise_mps2"}
_PROBABILITY = {"sensors.sonar_dropout", "sensors.sonar_spike_rate"}
#: Samples of a normal distribution are cut at mean +- this many std (a physical parameter cannot be
#: infinite; the same box bounds the gradient search).
NORMAL_CUT = 4.0


@dataclasses.dataclass(frozen=True)
class Quantity:
    """One uncertain key: ``size`` design dimensions (one per element)."""

    name: str
    """``section.key`` as in the file."""
    shape: tuple
    distribution: str
    params: dict
    """Parameters broadcast to ``shape`` and flattened (float64 arrays), in the key's file unit."""

    @property
    def size(self) -> int:
        """Value columns (one per element)."""
        return int(np.prod(self.shape, dtype=int)) if self.shape else 1

    @property
    def design_dims(self) -> int:
        """Design dimensions: one per element, except a ``choice`` picks its whole array with one."""
        return 1 if self.distribution == "choice" else self.size

    def design_columns(self) -> list[str]:
        return [self.name] if self.distribution == "choice" else self.columns()

    def columns(self) -> list[str]:
        if not self.shape:
            return [self.name]
        return [self.name + "".join(f"[{i}]" for i in idx) for idx in np.ndindex(*self.shape)]

    def transform(self, u: np.ndarray) -> np.ndarray:
        """(n, design_dims) design points in [0, 1) -> (n, size) values in the file unit (float64)."""
        from scipy import stats

        p = self.params
        if self.distribution == "uniform":
            return p["low"] + u * (p["high"] - p["low"])
        if self.distribution == "log_uniform":
            lo, hi = np.log(p["low"]), np.log(p["high"])
            return np.exp(lo + u * (hi - lo))
        if self.distribution == "normal":
            lo, hi = stats.norm.cdf(-NORMAL_CUT), stats.norm.cdf(NORMAL_CUT)
            return p["mean"] + p["std"] * stats.norm.ppf(lo + u * (hi - lo))
        if self.distribution == "bernoulli":
            return (u < p["probability"]).astype(np.float64)
        values = p["values"]  # (k, size): one draw picks a whole row
        pick = np.minimum((u[:, 0] * len(values)).astype(int), len(values) - 1)
        return values[pick]

    def bounds(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(low, high) of the support in the file unit, or None for a discrete quantity."""
        p = self.params
        if self.distribution in ("uniform", "log_uniform"):
            return p["low"], p["high"]
        if self.distribution == "normal":
            return p["mean"] - NORMAL_CUT * p["std"], p["mean"] + NORMAL_CUT * p["std"]
        return None


@dataclasses.dataclass(frozen=True)
class Spread:
    """A parsed uncertainty file."""

    path: str
    quantities: tuple
    method: str = "sobol"
    seed: int = 0
    sobol_indices: bool = False
    settling_time_s: float | None = None
    settling_band_pct: float = 2.0
    min_wall_clearance_m: float = 0.0
    text_hash: str = ""

    @property
    def dims(self) -> int:
        """Value columns."""
        return sum(q.size for q in self.quantities)

    @property
    def design_dims(self) -> int:
        return sum(q.design_dims for q in self.quantities)

    def columns(self) -> list[str]:
        return [c for q in self.quantities for c in q.columns()]

    def design_columns(self) -> list[str]:
        return [c for q in self.quantities for c in q.design_columns()]

    def slices(self):
        """``(quantity, slice)`` of each quantity's columns in a (n, dims) values array."""
        start = 0
        for q in self.quantities:
            yield q, slice(start, start + q.size)
            start += q.size

    def transform(self, u: np.ndarray) -> np.ndarray:
        """(n, design_dims) design points -> (n, dims) values in file units."""
        u = np.atleast_2d(np.asarray(u, np.float64))
        out = np.empty((u.shape[0], self.dims))
        d = 0
        for q, s in self.slices():
            out[:, s] = q.transform(u[:, d:d + q.design_dims])
            d += q.design_dims
        return out

    def quantity(self, name):
        return next((q for q in self.quantities if q.name == name), None)


def _num(path, where, x):
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise ConfigError(f"{path}: {where}: expected a number, got {x!r}")
    if not math.isfinite(float(x)):
        raise ConfigError(f"{path}: {where}: must be finite, got {x}")
    return float(x)


def _array(path, where, x, shape):
    """A number or a nested list of numbers, broadcast to ``shape``, flattened."""
    def walk(v, w):
        if isinstance(v, list):
            return [walk(e, f"{w}[{i}]") for i, e in enumerate(v)]
        return _num(path, w, v)
    a = np.asarray(walk(x, where), np.float64)
    if a.ndim and a.shape != shape:
        raise ConfigError(f"{path}: {where}: expected a number or shape {list(shape)}, got shape {list(a.shape)}")
    return np.broadcast_to(a, shape).reshape(-1).copy() if shape else a.reshape(1).copy()


_PARAMS = {"uniform": ({"low", "high"}, {"percent"}), "normal": ({"mean", "std"}, {"percent"}),
           "log_uniform": ({"low", "high"}, None), "choice": ({"values"}, None),
           "bernoulli": ({"probability"}, None)}


def _quantity(path, name, body, nominal) -> Quantity:
    where = f"[{name}]"
    shape = KEYS[name][0]
    if not isinstance(body, dict):
        raise ConfigError(f"{path}: {where}: expected a table with a distribution")
    dist = body.get("distribution")
    if dist not in DISTRIBUTIONS:
        raise ConfigError(f"{path}: {where} distribution: expected one of {', '.join(DISTRIBUTIONS)}, got {dist!r}")
    if (dist == "bernoulli") != (name == "pumps.stuck_off"):
        raise ConfigError(f"{path}: {where} distribution: {'only bernoulli' if dist != 'bernoulli' else 'bernoulli'}"
                          f" {'applies to' if dist != 'bernoulli' else 'is only for'} pumps.stuck_off")
    keys = set(body) - {"distribution"}
    full, alt = _PARAMS[dist]
    if alt is not None and keys == alt:
        if nominal is None:
            raise ConfigError(f"{path}: {where} percent: this quantity has no scenario value to take a percentage "
                              f"of; give {' and '.join(sorted(full))}")
        pct = _num(path, f"{where} percent", body["percent"])
        if pct <= 0:
            raise ConfigError(f"{path}: {where} percent: must be > 0, got {pct}")
        v = np.broadcast_to(np.asarray(nominal, np.float64), shape).reshape(-1) if shape else np.atleast_1d(
            np.asarray(nominal, np.float64))
        if np.any(v == 0):  # an empty range, reported below as 'high must be > low'
            raise ConfigError(f"{path}: {where} percent: the scenario's value is {v.tolist() if shape else 0.0}, "
                              f"a percentage of 0 is no spread; give {' and '.join(sorted(full))}")
        half = np.abs(v) * pct / 100.0
        params = {"low": v - half, "high": v + half} if dist == "uniform" else {"mean": v.copy(), "std": half}
    elif keys == full:
        if dist == "choice":
            vals = body["values"]
            if not isinstance(vals, list) or not vals:
                raise ConfigError(f"{path}: {where} values: expected a non-empty list")
            params = {"values": np.stack([_array(path, f"{where} values[{i}]", v, shape)
                                          for i, v in enumerate(vals)])}
        else:
            params = {k: _array(path, f"{where} {k}", body[k], shape) for k in sorted(full)}
    else:
        unknown = keys - full - (alt or set())
        if unknown:
            raise ConfigError(f"{path}: {where} {sorted(unknown)[0]}: unknown parameter for {dist} "
                              f"(give {' and '.join(sorted(full))}{' or percent' if alt else ''})")
        missing = sorted(full - keys)
        raise ConfigError(f"{path}: {where} {missing[0] if missing else 'percent'}: {dist} needs "
                          f"{' and '.join(sorted(full))}{' (or percent alone)' if alt else ''}")
    p = params
    if dist in ("uniform", "log_uniform") and not np.all(p["high"] > p["low"]):
        raise ConfigError(f"{path}: {where} high: must be > low, got low={p['low'].tolist()} high={p['high'].tolist()}")
    if dist == "log_uniform" and not np.all(p["low"] > 0):
        raise ConfigError(f"{path}: {where} low: log_uniform needs low > 0, got {p['low'].tolist()}")
    if dist == "normal" and not np.all(p["std"] > 0):
        raise ConfigError(f"{path}: {where} std: must be > 0, got {p['std'].tolist()}")
    if dist == "bernoulli" and not np.all((p["probability"] >= 0) & (p["probability"] <= 1)):
        raise ConfigError(f"{path}: {where} probability: must be in [0, 1], got {p['probability'].tolist()}")
    q = Quantity(name=name, shape=shape, distribution=dist, params=params)
    # the support must be physical (a normal's support is its cut at NORMAL_CUT std)
    b = q.bounds()
    lo, hi = (b if b is not None else ((p["values"].min(0), p["values"].max(0)) if dist == "choice" else (0, 1)))
    bad = None
    if name in _POSITIVE and not np.all(np.asarray(lo) > 0):
        bad = "> 0"
    elif name in _NONNEGATIVE and not np.all(np.asarray(lo) >= 0):
        bad = ">= 0"
    elif name in _PROBABILITY and not (np.all(np.asarray(lo) >= 0) and np.all(np.asarray(hi) <= 1)):
        bad = "in [0, 1]"
    section, key = name.split(".", 1)
    if not bad and (section, key) in PLAUSIBLE:  # the scenario file's own bounds: a unit slip, not a vehicle
        plo, phi = PLAUSIBLE[(section, key)]
        if not (np.all(np.asarray(lo) >= plo) and np.all(np.asarray(hi) <= phi)):
            bad = f"within the scenario file's plausible {plo:g} to {phi:g}"
    if not bad and name == "initial.pitch_deg" and not (np.all(np.asarray(lo) > -90) and np.all(np.asarray(hi) < 90)):
        bad = "inside +-90 deg (the Euler angles are singular there)"
    if bad:
        extra = f" (a normal is cut at mean +- {NORMAL_CUT:g} std)" if dist == "normal" else ""
        raise ConfigError(f"{path}: {where}: every value must be {bad}, the distribution reaches "
                          f"{np.asarray(lo).min():g}..{np.asarray(hi).max():g}{extra}")
    return q


def support(q: Quantity) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) per element of the values a quantity can take, in its file unit."""
    b = q.bounds()
    if b is not None:
        return b
    if q.distribution == "choice":
        return q.params["values"].min(0), q.params["values"].max(0)
    return np.zeros(q.size), np.ones(q.size)


def check_for_scenario(spread: Spread, scenario, scenario_path) -> None:
    """What a spread may reach depends on the scenario too: a pump lag the plant step must resolve."""
    from ..integrator import RK4_STABLE

    q = spread.quantity("vehicle.pump_time_constant_s")
    dt = float(np.asarray(scenario.dt))
    if q is not None and float(np.min(support(q)[0])) * RK4_STABLE < dt:
        raise ConfigError(f"{spread.path}: [vehicle.pump_time_constant_s]: reaches {float(np.min(support(q)[0])):g} s, "
                          f"below the {dt / RK4_STABLE:.3g} s the scenario's dt_s = {dt:g} s resolves (RK4 is "
                          f"unstable beyond dt = {RK4_STABLE:g} time constants; {scenario_path})")


_DESIGN = {"method": "sobol", "seed": 0, "sobol_indices": False}
_FAILURE = {"settling_time_s": None, "settling_band_pct": 2.0, "min_wall_clearance_m": 0.0}


def spread_from_doc(path, doc: dict, nominal: dict | None = None) -> Spread:
    """Parse an uncertainty document; ``nominal`` maps ``section.key`` to the scenario's value (file unit)."""
    nominal = nominal or {}
    quantities = []
    design, failure = dict(_DESIGN), dict(_FAILURE)
    for section, body in doc.items():
        if section in ("design", "failure"):
            table, defaults = (design, _DESIGN) if section == "design" else (failure, _FAILURE)
            if not isinstance(body, dict):
                raise ConfigError(f"{path}: {section}: expected a [{section}] table")
            for k, v in body.items():
                if k not in defaults:
                    raise ConfigError(f"{path}: [{section}] {k}: unknown key (known: {', '.join(defaults)})")
                table[k] = v
            continue
        sections = sorted({k.split(".")[0] for k in KEYS})
        if section not in sections:
            raise ConfigError(f"{path}: [{section}]: unknown section (known: {', '.join(sections + ['design', 'failure'])})")
        if not isinstance(body, dict):
            raise ConfigError(f"{path}: {section}: expected [{section}.<key>] tables")
        for key, table in body.items():
            name = f"{section}.{key}"
            if name not in KEYS:
                known = sorted(k.split(".", 1)[1] for k in KEYS if k.startswith(section + "."))
                hint = ""
                if section in _SECTIONS and key in _SECTIONS[section]:
                    hint = " (a scenario key, but not one this tool can perturb per sample)"
                raise ConfigError(f"{path}: [{name}]: unknown uncertain quantity{hint} (known in [{section}]: "
                                  f"{', '.join(known)})")
            quantities.append(_quantity(path, name, table, nominal.get(name)))
    if design["method"] not in DESIGNS:
        raise ConfigError(f"{path}: [design] method: expected one of {', '.join(DESIGNS)}, got {design['method']!r}")
    seed = design["seed"]
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"{path}: [design] seed: expected an integer >= 0, got {seed!r}")
    if not isinstance(design["sobol_indices"], bool):
        raise ConfigError(f"{path}: [design] sobol_indices: expected true or false, got {design['sobol_indices']!r}")
    settle = failure["settling_time_s"]
    if settle is not None:
        settle = _num(path, "[failure] settling_time_s", settle)
        if settle <= 0:
            raise ConfigError(f"{path}: [failure] settling_time_s: must be > 0, got {settle}")
    clearance = _num(path, "[failure] min_wall_clearance_m", failure["min_wall_clearance_m"])
    band = _num(path, "[failure] settling_band_pct", failure["settling_band_pct"])
    if not 0 < band < 100:
        raise ConfigError(f"{path}: [failure] settling_band_pct: must be in (0, 100), got {band}")
    if not quantities:
        raise ConfigError(f"{path}: no uncertain quantity (add a table such as [vehicle.Y_vv])")
    if "environment.turbulence_time_scale_s" in {q.name for q in quantities} and \
            "environment.turbulence_intensity_mps" not in {q.name for q in quantities}:
        raise ConfigError(f"{path}: [environment.turbulence_time_scale_s]: needs "
                          f"[environment.turbulence_intensity_mps] too")
    return Spread(path=str(path), quantities=tuple(quantities), method=design["method"], seed=seed,
                  sobol_indices=design["sobol_indices"], settling_time_s=settle, settling_band_pct=band,
                  min_wall_clearance_m=clearance,
                  text_hash=hashlib.sha256(repr(doc).encode()).hexdigest())


def scenario_nominal(scenario_doc: dict) -> dict:
    """``section.key -> value`` (file unit) the scenario file gives or defaults to, for ``percent``."""
    from ..vehicle import COEFFICIENT_SETS

    out = {}
    for section, keys in _SECTIONS.items():
        body = {**keys, **scenario_doc.get(section, {})}
        for k, v in body.items():
            if v is not None and not isinstance(v, (str, bool)):
                out[f"{section}.{k}"] = v
    vdoc = scenario_doc.get("vehicle", {})
    # keys the loader derives when the file leaves them out: the same defaults here
    from ..jets import paper_jets
    jets = paper_jets()
    out.setdefault("vehicle.A_1_m2", float(np.asarray(jets.area)[0]))
    out.setdefault("vehicle.A_7_m2", float(np.asarray(jets.area)[6]))
    out.setdefault("vehicle.L_J_m", float(np.asarray(jets.lever)))
    if "vehicle.inertia_kgm2" not in out:
        m, length = float(out["vehicle.mass_kg"]), float(out["vehicle.length_m"])
        r2 = float(out["vehicle.frontal_area_m2"]) / math.pi
        iy = m * (3 * r2 + length**2) / 12.0
        out["vehicle.inertia_kgm2"] = [0.5 * m * r2, iy, iy]
    out.setdefault("sensors.mount_offsets_m", [[0.0] * 3] * 3)
    out.setdefault("sensors.angle_errors_deg", [0.0] * 3)
    name = vdoc.get("coefficients", "paper")
    for k in TABLE_II_NAMES:
        if vdoc.get(k) is None and name in COEFFICIENT_SETS:
            out[f"vehicle.{k}"] = COEFFICIENT_SETS[name][k]
    return out


def load_spread(path, scenario_doc: dict | None = None) -> Spread:
    """Read an uncertainty TOML file; raises :class:`~jaxauv.io.ConfigError`."""
    return spread_from_doc(path, read_toml(path), scenario_nominal(scenario_doc or {}))
