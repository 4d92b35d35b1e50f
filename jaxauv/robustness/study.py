"""A robustness study: chunked batched rollouts, per-sample metrics, streamed envelopes, atomic chunk files.

Runs are cut into chunks of a fixed size K (the last one padded with copies of
its last run, then trimmed), each one ``jit(vmap(rollout))`` call that returns
only per-sample metrics and the stepped axes subsampled in time; so memory
is bounded by K, never by the study's size.  Time envelopes are streamed as
fixed histograms per time bin (integer counts, summed across chunks: exact and
independent of the order chunks finish in); percentiles are read from the
summed histograms, to a bin width.

The chunk function is a pure function of the chunk's index: its design rows and
noise keys come from the global run indices (:mod:`.sampling`).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import io as _io
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from .._util import batch_compiler_options
from ..evaluate import AXIS_UNITS, step_final, step_finals, step_tolerance
from ..jets import AXES
from ..metrics import step_info
from ..simulate import rollout
from . import sampling
from .perturb import Base, layout, nominal_values, perturb, to_si

#: Window of the pump-activity figure [s] (the settled part of a 60 s run).
ACTIVITY_WINDOW_S = 20.0
#: Envelope histogram: bins per stepped axis, and the range as a multiple of the step around it.
ENVELOPE_BINS = 200
ENVELOPE_MARGIN = 1.0
#: At most this many time bins per envelope (the signals are subsampled to it).
ENVELOPE_TIMES = 300
FAILURE_MODES = ("wall_contact", "not_settled", "nonfinite", "controller_faults")
STEP_METRICS = ("rise_time_s", "settling_time_s", "overshoot_pct", "steady_state_error")


def pump_activity_pct(pump_flows, max_flow, period, window_s=ACTIVITY_WINDOW_S):
    """(7,) RMS change of each pump's delivered flow per control period over the last ``window_s``, % of full flow.

    ``pump_flows`` (ticks, 7) [m^3/s] sampled once per control period.  Chatter of a
    switching controller shows here as a large figure for a settled loop.
    """
    n = pump_flows.shape[0]
    last = min(n - 1, max(1, int(round(window_s / period))))
    d = jnp.diff(pump_flows[n - 1 - last:], axis=0) / max_flow
    return 100.0 * jnp.sqrt(jnp.mean(d * d, axis=0))


@dataclasses.dataclass(frozen=True)
class StudySpec:
    """Everything that determines a study's numbers (its hash names it in the manifest)."""

    scenario_path: str
    scenario_text: str
    spread_path: str
    spread_text: str
    gains: dict
    n_base: int
    chunk: int
    dtype: str = "float32"

    def digest(self) -> str:
        body = json.dumps({"scenario": self.scenario_text, "spread": self.spread_text, "gains": self.gains,
                           "n": self.n_base, "chunk": self.chunk, "dtype": self.dtype}, sort_keys=True)
        return hashlib.sha256(body.encode()).hexdigest()[:16]


def spec_from_files(scenario_path, spread_path, gains, n_base, chunk, dtype="float32") -> StudySpec:
    from ..io import ConfigError, read_text

    texts = [read_text(p) for p in (scenario_path, spread_path)]
    if n_base < 1:
        raise ConfigError(f"--samples: expected an integer >= 1, got {n_base}")
    if chunk < 1:
        raise ConfigError(f"--chunk: expected an integer >= 1, got {chunk}")
    return StudySpec(str(scenario_path), texts[0], str(spread_path), texts[1], gains.to_dict(), int(n_base),
                     int(chunk), dtype)


class Study:
    """A parsed study and its compiled chunk function (build it once per process: :func:`get_study`)."""

    def __init__(self, spec: StudySpec):
        import tomllib

        from ..io import ConfigError, _scenario_and_seed
        from ..pid import Gains
        from .perturb import check_sensors_needed
        from .spread import check_for_scenario, scenario_nominal, spread_from_doc

        self.spec = spec
        dtype = jnp.dtype(spec.dtype)
        if dtype == jnp.float64 and not jax.config.jax_enable_x64:
            raise ConfigError("dtype float64 needs JAX_ENABLE_X64=1")
        try:
            sdoc = tomllib.loads(spec.scenario_text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{spec.scenario_path}: malformed TOML: {exc}") from None
        try:
            udoc = tomllib.loads(spec.spread_text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{spec.spread_path}: malformed TOML: {exc}") from None
        vehicle, scenario, seed = _scenario_and_seed(spec.scenario_path, sdoc)
        self.nominal_doc = scenario_nominal(sdoc)
        self.spread = spread_from_doc(spec.spread_path, udoc, self.nominal_doc)
        check_sensors_needed(self.spread, scenario, spec.scenario_path)
        check_for_scenario(self.spread, scenario, spec.scenario_path)
        gains = Gains.from_dict(spec.gains)
        self.base = Base(vehicle=vehicle, scenario=scenario, gains=gains,
                         inertia_from_mass=sdoc.get("vehicle", {}).get("inertia_kgm2") is None, seed=seed)
        self.layout = layout(self.spread)
        self.n_runs = sampling.total_runs(self.spread, spec.n_base)
        self.n_chunks = -(-self.n_runs // spec.chunk)
        nom = nominal_values(self.spread, self.nominal_doc)
        for q, s in self.spread.slices():  # inertias derived by the loader: take them from the vehicle
            if q.name == "vehicle.inertia_kgm2" and np.isnan(nom[s]).any():
                nom[s] = np.asarray(vehicle.inertia, float)
        self.nominal = nom
        sc = scenario
        self.period = float(np.asarray(sc.control_period))
        self.ticks = sc.ticks
        raw = np.broadcast_to(np.asarray(sc.setpoint, np.float64), (sc.ticks, 5))[-1]
        start = np.array([0.0, *np.asarray(sc.eta0, np.float64)[[1, 2, 4, 5]]])
        sp = step_finals(start, raw)  # yaw: the heading the controller turns to, the short way
        self.stepped = tuple(a for k, a in enumerate(AXES)
                             if abs(sp[k] - start[k]) > step_tolerance(np.asarray(sc.setpoint).dtype, raw[k], start[k]))
        self.stride = max(1, -(-sc.ticks // ENVELOPE_TIMES))
        self.times = np.arange(0, sc.ticks, self.stride) * self.period
        scale = np.array([AXIS_UNITS[a][1] for a in AXES])
        lo, hi = [], []
        for a in self.stepped:
            k = AXES.index(a)
            y0, yf, step = start[k] * scale[k], sp[k] * scale[k], abs(sp[k] - start[k]) * scale[k]
            lo.append(min(y0, yf) - ENVELOPE_MARGIN * step)
            hi.append(max(y0, yf) + ENVELOPE_MARGIN * step)
        self.env_lo, self.env_hi = np.array(lo), np.array(hi)
        self.metric_names = self._metric_names()
        self.root_key = jax.random.fold_in(jax.random.key(self.spread.seed), seed)
        self._fn = jax.jit(jax.vmap(self._one), compiler_options=batch_compiler_options() or None)

    # ------------------------------------------------------------------ one run, traced
    def _metric_names(self):
        names = []
        for a in self.stepped:
            unit = AXIS_UNITS[a][0]
            names += [f"{a}.rise_time_s", f"{a}.settling_time_s", f"{a}.overshoot_pct",
                      f"{a}.steady_state_error_{unit}"]
        return names + ["min_wall_clearance_m", "peak_contact_force_n", "first_contact_time_s", "y_at_min_clearance_m",
                        "z_at_min_clearance_m", "pitch_at_min_clearance_deg", "yaw_at_min_clearance_deg",
                        "pump_activity_pct", "sonar_fix_fraction", "controller_faults",
                        "nonfinite"]

    def _one(self, x_si, noise_index):
        base = self.base
        key = jax.random.fold_in(self.root_key, noise_index)
        k_sensors, k_turbulence = jax.random.split(key)
        vehicle, scenario = perturb(base, self.layout, x_si, k_turbulence)
        traj = rollout(vehicle, base.gains, scenario, key=k_sensors if scenario.sensors is not None else None,
                       vectorised=True)
        return self._metrics(traj, scenario)

    def _metrics(self, traj, scenario):
        dtype = traj.eta.dtype
        scale = jnp.asarray([AXIS_UNITS[a][1] for a in AXES], dtype)
        signals = jnp.stack([traj.nu[:, 0], traj.eta[:, 1], traj.eta[:, 2], traj.eta[:, 4], traj.eta[:, 5]],
                            axis=1) * scale
        sp = traj.setpoint[-1]
        sp = sp.at[4].set(step_final("yaw", traj.eta[0, 5], sp[4])) * scale  # as jaxauv evaluate measures it
        out = []
        for a in self.stepped:
            k = AXES.index(a)
            s = step_info(traj.t, signals[:, k], signals[0, k], sp[k],
                          settling_threshold=self.spread.settling_band_pct / 100.0)
            out += [s.rise_time, s.settling_time, s.overshoot, s.steady_state_error]
        clr = traj.wall_clearance
        i_min = jnp.argmin(clr)
        touch = clr <= self.spread.min_wall_clearance_m
        first = jnp.where(jnp.any(touch), traj.t[jnp.argmax(touch)], jnp.nan)
        activity = jnp.max(pump_activity_pct(traj.pump_flows, self.base.vehicle.pumps.max_flow, self.period))
        finite = (jnp.all(jnp.isfinite(traj.eta)) & jnp.all(jnp.isfinite(traj.nu))
                  & jnp.all(jnp.isfinite(traj.pump_flows)))
        deg = 180.0 / jnp.pi
        out += [jnp.min(clr), jnp.max(traj.contact_force), first, traj.eta[i_min, 1], traj.eta[i_min, 2], traj.eta[i_min, 4] * deg,
                traj.eta[i_min, 5] * deg, activity,
                jnp.mean(traj.fix_valid.astype(dtype)), traj.faults.astype(dtype), (~finite).astype(dtype)]
        return jnp.stack([jnp.asarray(o, dtype) for o in out]), signals[::self.stride]

    # ------------------------------------------------------------------ chunks
    def chunk_runs(self, c: int):
        start = c * self.spec.chunk
        stop = min(start + self.spec.chunk, self.n_runs)
        if not 0 <= start < self.n_runs:
            raise ValueError(f"chunk {c} outside 0..{self.n_chunks - 1}")
        return start, stop

    def inputs(self, start, stop):
        """Design of runs ``start..stop-1``: values in file units, roles, base and noise indices."""
        u, role, base, noise = sampling.design(self.spread, self.spec.n_base, start, stop)
        return self.spread.transform(u), role, base, noise

    def evaluate(self, values, noise, device=None):
        """Metrics (n, M) and subsampled signals (n, T, 5) of runs given by their values (file units) and noise.

        Padded to the chunk shape (copies of the last run), so every call is the
        same compiled program and gives the same bits for the same run.
        """
        n = len(values)
        k = self.spec.chunk
        outs_m, outs_s = [], []
        for s in range(0, n, k):
            v, z = values[s:s + k], noise[s:s + k]
            m = len(v)
            if m < k:
                v = np.concatenate([v, np.repeat(v[-1:], k - m, axis=0)])
                z = np.concatenate([z, np.repeat(z[-1:], k - m)])
            x = jnp.asarray(to_si(self.spread, v), self.spec.dtype)
            z = jnp.asarray(z, jnp.int32)
            # always committed to a device: uncommitted inputs would be another cache entry of the same
            # program (a second compile of the chunk function in the same process)
            x, z = jax.device_put((x, z), jax.local_devices()[0] if device is None else device)
            metrics, signals = self._fn(x, z)
            outs_m.append(np.asarray(metrics)[:m])
            outs_s.append(np.asarray(signals)[:m])
        return np.concatenate(outs_m), np.concatenate(outs_s)

    def run_chunk(self, c: int, device=None) -> dict:
        start, stop = self.chunk_runs(c)
        values, role, base, noise = self.inputs(start, stop)
        metrics, signals = self.evaluate(values, noise, device)
        return {"chunk": np.int64(c), "index": np.arange(start, stop), "values": values, "role": role,
                "metrics": metrics.astype(np.float64), "histogram": self.histogram(signals, metrics)}

    def histogram(self, signals, metrics):
        """(T, A, bins + 2) counts of the stepped axes per time bin (under/overflow at the ends)."""
        nb = ENVELOPE_BINS
        ks = [AXES.index(a) for a in self.stepped]
        ok = metrics[:, self.metric_names.index("nonfinite")] == 0
        y = signals[ok][:, :, ks].astype(np.float64)  # (n, T, A)
        width = (self.env_hi - self.env_lo) / nb
        b = np.floor((y - self.env_lo) / width).astype(np.int64) + 1
        b = np.clip(b, 0, nb + 1)
        t_n, a_n = y.shape[1], y.shape[2]
        flat = (np.arange(t_n)[None, :, None] * a_n + np.arange(a_n)[None, None, :]) * (nb + 2) + b
        return np.bincount(flat.ravel(), minlength=t_n * a_n * (nb + 2)).reshape(t_n, a_n, nb + 2)


class _SpecKey:
    """A spec as a cache key (its gains are a dict, so the spec itself does not hash)."""

    def __init__(self, spec):
        self.spec, self.key = spec, spec.digest()

    def __hash__(self):
        return hash(self.key)

    def __eq__(self, other):
        return isinstance(other, _SpecKey) and other.key == self.key


@functools.lru_cache(maxsize=2)
def _cached_study(k: _SpecKey) -> Study:
    return Study(k.spec)


def get_study(spec: StudySpec) -> Study:
    """The process's :class:`Study` for a spec (parsed and compiled once per process)."""
    return _cached_study(_SpecKey(spec))


def compute_chunk(spec: StudySpec, c: int) -> dict:
    """What an engine runs for chunk ``c`` (a plain function of picklable arguments, for Dask)."""
    return get_study(spec).run_chunk(c)


# ---------------------------------------------------------------------- files

MANIFEST = "manifest.json"


def chunk_path(out, c):
    return os.path.join(out, "chunks", f"chunk_{c:06d}.npz")


def write_chunk(out, result: dict) -> None:
    """One chunk's file, whole or not at all (a temporary file, then a rename)."""
    from ..io import atomic_write

    buf = _io.BytesIO()
    np.savez_compressed(buf, **result)
    atomic_write(chunk_path(out, int(result["chunk"])), buf.getvalue())


def read_chunk(out, c):
    """A chunk's arrays, or None when its file is missing or unreadable (it is then recomputed)."""
    try:
        with np.load(chunk_path(out, c)) as z:
            return {k: z[k] for k in z.files}
    except (FileNotFoundError, OSError, ValueError, EOFError):
        return None
    except Exception:  # noqa: BLE001 - a truncated zip raises BadZipFile and friends
        return None


def manifest(study: Study, engine: str) -> dict:
    import platform

    import scipy

    spec = study.spec
    try:
        from importlib.metadata import version
        jv = version("jaxauv")
    except Exception:  # noqa: BLE001
        jv = "unknown"
    return {"spec_hash": spec.digest(), "versions": {"jaxauv": jv, "jax": jax.__version__, "numpy": np.__version__,
                                                       "scipy": scipy.__version__, "python": platform.python_version()},
            "dtype": spec.dtype, "chunk": spec.chunk, "seed": study.spread.seed, "scenario_seed": study.base.seed,
            "design": study.spread.method, "sobol_indices": study.spread.sobol_indices, "samples": spec.n_base,
            "runs": study.n_runs, "chunks": study.n_chunks, "columns": study.spread.columns(),
            "metrics": study.metric_names, "scenario": spec.scenario_path, "spread": spec.spread_path,
            "engine_first_run": engine}


class Progress:
    """A one-line progress bar on stderr: runs, runs/s, ETA, failures so far."""

    def __init__(self, total, stream=None, enabled=True):
        import sys

        self.total, self.stream, self.enabled = total, stream or sys.stderr, enabled
        self.t0, self.done, self.fresh, self.failures = time.perf_counter(), 0, 0, 0
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()

    def update(self, runs, failures, fresh=True):
        self.done += runs
        self.fresh += runs if fresh else 0
        self.failures += failures
        if not self.enabled:
            return
        dt = time.perf_counter() - self.t0
        rate = self.fresh / dt if dt > 0 else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else float("nan")
        width = 30
        fill = int(width * self.done / max(self.total, 1))
        line = (f"[{'#' * fill}{'.' * (width - fill)}] {self.done}/{self.total} runs  {rate:.1f} runs/s  "
                f"ETA {eta:.0f} s  failures {self.failures}")
        self.stream.write(("\r" + line) if self.tty else line + "\n")
        self.stream.flush()

    def close(self):
        if self.enabled and self.tty:
            self.stream.write("\n")


def run_study(spec: StudySpec, out: str, *, engine=None, resume=False, progress=True, log=None):
    """Run (or resume) a study into ``out``; returns ``(study, merged)`` with the per-run arrays merged.

    ``engine`` (:mod:`.engines`) computes missing chunks; the driver alone
    writes files.  Refuses to mix studies: an existing manifest must have the
    same spec hash (and ``resume``), otherwise a :class:`~jaxauv.io.ConfigError`.
    """
    from ..io import ConfigError, atomic_write
    from .engines import InProcess

    engine = engine or InProcess()
    study = get_study(spec)
    os.makedirs(os.path.join(out, "chunks"), exist_ok=True)
    mpath = os.path.join(out, MANIFEST)
    if os.path.exists(mpath):
        try:
            with open(mpath) as fh:
                old = json.load(fh)
        except ValueError:
            raise ConfigError(f"{mpath}: malformed manifest") from None
        if not resume:
            raise ConfigError(f"{out}: holds a study already (use --resume to continue it, or a new --out)")
        if old.get("spec_hash") != spec.digest():
            raise ConfigError(f"{mpath}: spec_hash: the study in {out} was run with other inputs "
                              f"({old.get('spec_hash')} != {spec.digest()}); use a new --out")
    else:
        atomic_write(mpath, json.dumps(manifest(study, engine.name), indent=2) + "\n")
    merged = Merged(study)
    bar = Progress(study.n_runs, enabled=progress)
    missing = []
    for c in range(study.n_chunks):
        r = read_chunk(out, c) if resume else None
        if r is not None and r["metrics"].shape == (len(r["index"]), len(study.metric_names)):
            merged.add(r)
            bar.update(len(r["index"]), merged.failures_in(r), fresh=False)
        else:
            missing.append(c)
    if log is not None and resume:
        log(f"resume: {study.n_chunks - len(missing)} of {study.n_chunks} chunks on disk, computing {len(missing)}")
    t0 = time.perf_counter()
    first = None
    for r in engine.run(spec, missing):
        write_chunk(out, r)
        merged.add(r)
        bar.update(len(r["index"]), merged.failures_in(r))
        if first is None:
            first = (time.perf_counter(), len(r["index"]))
    bar.close()
    merged.compute_s = time.perf_counter() - t0
    if first is not None and len(missing) > 1:  # the rate once compiled: from the first finished chunk on
        merged.steady = (time.perf_counter() - first[0],
                         sum(min(spec.chunk, study.n_runs - c * spec.chunk) for c in missing) - first[1])
    merged.computed_runs = sum(min(study.spec.chunk, study.n_runs - c * study.spec.chunk) for c in missing)
    return study, merged


class Merged:
    """Per-run arrays of a whole study (bounded by runs x columns) and the summed envelope histograms."""

    def __init__(self, study: Study):
        n, m = study.n_runs, len(study.metric_names)
        self.study = study
        self.values = np.full((n, study.spread.dims), np.nan)
        self.metrics = np.full((n, m), np.nan)
        self.role = np.zeros(n, np.int64)
        self.have = np.zeros(n, bool)
        nb = ENVELOPE_BINS + 2
        self.histogram = np.zeros((len(study.times), len(study.stepped), nb), np.int64)
        self.compute_s = 0.0
        self.computed_runs = 0
        self.steady = None
        """(seconds, runs) after the first finished chunk: the rate without the compile."""

    def add(self, r):
        i = np.asarray(r["index"])
        self.values[i] = r["values"]
        self.metrics[i] = r["metrics"]
        self.role[i] = r["role"]
        self.have[i] = True
        self.histogram += r["histogram"]

    def failures_in(self, r) -> int:
        return int(np.sum(failure_table(self.study, np.asarray(r["metrics"]))["any"]))

    def column(self, name):
        return self.metrics[:, self.study.metric_names.index(name)]


def failure_table(study: Study, metrics: np.ndarray) -> dict:
    """Boolean (n,) per failure mode, and ``any``."""
    names = study.metric_names
    col = lambda n: metrics[:, names.index(n)]  # noqa: E731
    nonfinite = col("nonfinite") > 0
    contact = col("min_wall_clearance_m") <= study.spread.min_wall_clearance_m
    limit = study.spread.settling_time_s
    not_settled = np.zeros(len(metrics), bool)
    for a in study.stepped:
        st = col(f"{a}.settling_time_s")
        not_settled |= ~np.isfinite(st) | ((st > limit) if limit is not None else False)
    faults = col("controller_faults") > 0
    table = {"wall_contact": contact & ~nonfinite, "not_settled": not_settled & ~nonfinite,
             "nonfinite": nonfinite, "controller_faults": faults}
    table["any"] = np.logical_or.reduce([table[k] for k in FAILURE_MODES])
    return table


def envelope_percentiles(hist: np.ndarray, lo: float, hi: float, qs=(1, 5, 50, 95, 99)) -> np.ndarray:
    """Percentiles (len(qs), T) of one axis from its (T, bins + 2) counts, linear within a bin.

    A percentile that falls in the under/overflow bin is reported at the range's edge.
    """
    nb = hist.shape[-1] - 2
    edges = np.linspace(lo, hi, nb + 1)
    out = np.full((len(qs), hist.shape[0]), np.nan)
    for t in range(hist.shape[0]):
        h = hist[t].astype(np.float64)
        n = h.sum()
        if n == 0:
            continue
        cum = np.cumsum(h)
        for j, q in enumerate(qs):
            target = q / 100.0 * n
            b = int(np.searchsorted(cum, target, side="left"))
            if b == 0:
                out[j, t] = lo
            elif b == nb + 1:
                out[j, t] = hi
            else:
                before = cum[b - 1]
                frac = (target - before) / h[b] if h[b] > 0 else 0.5
                out[j, t] = edges[b - 1] + frac * (edges[b] - edges[b - 1])
    return out

