"""What a study reports: summary.json, a printed table, samples.parquet and figures (an edge module)."""

from __future__ import annotations

import json
import math
import os

import numpy as np

from ..evaluate import AXIS_UNITS
from ..jets import AXES
from . import sampling
from .stats import clopper_pearson, sobol_indices, spearman
from .study import ENVELOPE_BINS, ENVELOPE_MARGIN, FAILURE_MODES, Merged, Study, envelope_percentiles, failure_table

PERCENTILES = (5, 50, 95, 99)
WORST_COUNT = 5


def _clean(x):
    """JSON-safe: NaN/inf -> None, NumPy scalars -> Python."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    return x


def stats_rows(study: Study, merged: Merged) -> np.ndarray:
    """Runs that are independent draws: all of them, or A and B of a Saltelli design."""
    ok = merged.have.copy()
    if study.spread.sobol_indices:
        ok &= merged.role <= sampling.ROLE_B
    return ok


def worst_indices(study: Study, merged: Merged, count=WORST_COUNT) -> list[int]:
    """Runs ranked worst first: non-finite, then by the wall severity (:func:`.worst.severity`: the hardest
    strike, or the smallest clearance where nothing touched)."""
    from .worst import severity

    rows = np.flatnonzero(merged.have)
    sev = severity(study, merged.metrics[rows])
    key = np.where(~np.isfinite(sev), -np.inf, -sev)
    return [int(i) for i in rows[np.argsort(key, kind="stable")[:count]]]


def summarise(study: Study, merged: Merged, *, engine="", worst_case=None) -> dict:
    rows = stats_rows(study, merged)
    m = merged.metrics[rows]
    x = merged.values[rows]
    n = int(rows.sum())
    names = study.metric_names
    pct = {}
    for j, name in enumerate(names):
        col = m[:, j]
        fin = col[np.isfinite(col)]
        entry = {f"p{q}": (float(np.percentile(fin, q)) if fin.size else None) for q in PERCENTILES}
        entry["finite"] = int(fin.size)
        pct[name] = entry
    fails = failure_table(study, m)
    failure = {}
    for mode in FAILURE_MODES + ("any",):
        k = int(fails[mode].sum())
        lo, hi = clopper_pearson(k, n)
        failure[mode] = {"count": k, "runs": n, "probability": k / n if n else None, "ci95": [lo, hi]}
    cols = study.spread.columns()
    sens = {}
    for j, name in enumerate(names):
        if name in ("nonfinite", "controller_faults"):
            continue
        rho = spearman(x, m[:, j])
        sens[name] = {c: (float(r) if np.isfinite(r) else None) for c, r in zip(cols, rho)}
    out = {
        "scenario": study.spec.scenario_path, "spread": study.spec.spread_path, "spec_hash": study.spec.digest(),
        "design": study.spread.method, "seed": study.spread.seed, "samples": study.spec.n_base,
        "runs": study.n_runs, "runs_in_statistics": n, "chunk": study.spec.chunk, "dtype": study.spec.dtype,
        "engine": engine, "compute_s": merged.compute_s, "computed_runs": merged.computed_runs,
        "runs_per_s": (merged.computed_runs / merged.compute_s) if merged.compute_s > 0 else None,
        "runs_per_s_after_first_chunk": (merged.steady[1] / merged.steady[0]) if merged.steady and
        merged.steady[0] > 0 else None,
        "stepped_axes": list(study.stepped), "percentiles": pct, "failure": failure,
        "failure_thresholds": {"min_wall_clearance_m": study.spread.min_wall_clearance_m,
                               "settling_time_s": study.spread.settling_time_s,
                               "settling_band_pct": study.spread.settling_band_pct},
        "sensitivity_spearman": sens,
        "envelope_method": (f"fixed histograms per time bin ({len(study.times)} bins of "
                            f"{study.stride * study.period:g} s; {ENVELOPE_BINS} value bins per axis over the step's range widened by {ENVELOPE_MARGIN:g} step each way), summed over chunks; "
                            f"percentiles read from them, linear within a bin"),
    }
    if study.spread.sobol_indices:
        d = study.spread.design_dims
        ok = merged.have.reshape(-1, d + 2).all(axis=1)
        full = merged.metrics.reshape(-1, d + 2, len(names))[ok]
        idx = {}
        for j, name in enumerate(names):
            if name in ("nonfinite", "controller_faults"):
                continue
            s1, st = sobol_indices(full[:, :, j].reshape(-1), d)
            idx[name] = {c: {"first": float(a) if np.isfinite(a) else None, "total": float(b) if np.isfinite(b)
                             else None} for c, a, b in zip(study.spread.design_columns(), s1, st)}
        out["sobol_indices"] = {"estimators": "first order Saltelli (2010), total Jansen (1999)",
                                "base_points": int(ok.sum()), "indices": idx}
    worst = []
    table_all = failure_table(study, merged.metrics)
    for i in worst_indices(study, merged):
        worst.append({"index": i, "inputs": dict(zip(cols, merged.values[i])),
                      "metrics": dict(zip(names, merged.metrics[i])),
                      "failures": [k for k in FAILURE_MODES if table_all[k][i]]})
    out["worst"] = worst
    if worst_case is not None:
        out["worst_case"] = worst_case
    return _clean(out)


def envelopes(study: Study, merged: Merged) -> dict:
    """Per stepped axis: times and the 1, 5, 50, 95, 99 % envelopes from the summed histograms."""
    out = {"t_s": study.times.tolist(), "bin_width": {}, "axes": {}}
    for a_i, a in enumerate(study.stepped):
        lo, hi = study.env_lo[a_i], study.env_hi[a_i]
        p = envelope_percentiles(merged.histogram[:, a_i, :], lo, hi)
        unit = AXIS_UNITS[a][0]
        out["axes"][a] = {"unit": unit, **{f"p{q}": p[j].tolist() for j, q in enumerate((1, 5, 50, 95, 99))},
                          "outside_range": int(merged.histogram[:, a_i, [0, -1]].sum())}
        out["bin_width"][a] = (hi - lo) / (merged.histogram.shape[-1] - 2)
    return _clean(out)


def format_table(summary: dict) -> str:
    lines = [f"robustness: {summary['runs']} runs ({summary['runs_in_statistics']} in the statistics), "
             f"design {summary['design']}, chunk {summary['chunk']}, {summary['engine']}"]
    if summary.get("runs_per_s"):
        after = summary.get("runs_per_s_after_first_chunk")
        lines.append(f"computed {summary['computed_runs']} runs in {summary['compute_s']:.1f} s "
                     f"({summary['runs_per_s']:.1f} runs/s with the compile"
                     + (f", {after:.1f} runs/s after the first chunk)" if after else ")"))
    lines.append("")
    lines.append(f"{'metric':36s} {'p5':>11s} {'p50':>11s} {'p95':>11s} {'p99':>11s} {'finite':>7s}")
    f = lambda v: f"{v:11.4g}" if v is not None else f"{'-':>11s}"  # noqa: E731
    for name, e in summary["percentiles"].items():
        lines.append(f"{name:36s} {f(e['p5'])} {f(e['p50'])} {f(e['p95'])} {f(e['p99'])} {e['finite']:7d}")
    lines.append("")
    lines.append(f"{'failure mode':20s} {'count':>7s} {'p':>9s}  exact 95 % interval")
    for mode, e in summary["failure"].items():
        lo, hi = e["ci95"]
        lines.append(f"{mode:20s} {e['count']:7d} {e['probability']:9.4f}  [{lo:.4f}, {hi:.4f}]")
    lines.append("")
    lines.append("strongest rank correlations (Spearman):")
    for name in ("min_wall_clearance_m", "pump_activity_pct") + tuple(
            f"{a}.settling_time_s" for a in summary["stepped_axes"]):
        s = summary["sensitivity_spearman"].get(name)
        if not s:
            continue
        top = sorted(((k, v) for k, v in s.items() if v is not None), key=lambda kv: -abs(kv[1]))[:3]
        lines.append(f"  {name:30s} " + ", ".join(f"{k} {v:+.2f}" for k, v in top))
    if "sobol_indices" in summary:
        lines.append("Sobol' total indices of min_wall_clearance_m:")
        idx = summary["sobol_indices"]["indices"].get("min_wall_clearance_m", {})
        top = sorted(((k, v["total"]) for k, v in idx.items() if v["total"] is not None), key=lambda kv: -kv[1])[:5]
        lines.append("  " + ", ".join(f"{k} {v:.3f}" for k, v in top))
    lines.append("")
    lines.append("worst runs (hardest wall strike, else smallest wall clearance):")
    for w in summary["worst"]:
        g = lambda v: "n/a" if v is None else f"{v:.4g}"  # noqa: E731 - a non-finite run's figures are null
        lines.append(f"  run {w['index']}: peak contact force {g(w['metrics']['peak_contact_force_n'])} N, "
                     f"clearance {g(w['metrics']['min_wall_clearance_m'])} m, "
                     f"failures {','.join(w['failures']) or 'none'}")
    wc = summary.get("worst_case")
    if wc:
        lines.append("")
        for who, label in (("gradient", "worst case by gradients"), ("monte_carlo", "Monte Carlo worst")):
            e = wc[who]
            lines.append(f"{label:24s}: wall severity {e['wall_severity_m']:.4g} m (peak contact force "
                         f"{e['peak_contact_force_n']:.4g} N, clearance {e['min_wall_clearance_m']:.4g} m; hard logic) "
                         f"after {e['rollouts']} rollouts")
        cmp = wc.get("comparison")
        if cmp:
            lines.append(_verdict(cmp))
    return "\n".join(lines)


def _verdict(cmp: dict) -> str:
    """One line: the gradient worst case against its target, and if it fell short, where it did not look."""
    if cmp["met"]:
        return (f"target met: the gradient worst case is as severe as the Monte Carlo worst with "
                f"{100 * cmp['rollout_ratio']:.1f} % of its runs")
    ratio = cmp["severity_ratio"]
    text = (f"target missed: the gradient worst case reaches {'n/a' if ratio is None else f'{100 * ratio:.0f} %'} of "
            f"the Monte Carlo worst's severity with {100 * cmp['rollout_ratio']:.1f} % of its runs (the Monte Carlo's "
            f"worst within as many runs: {cmp['monte_carlo_worst_at_equal_rollouts_m']:.4g} m)")
    far = cmp.get("farthest_apart")
    if far:
        text += ("; the ascent is local, and the Monte Carlo worst lies elsewhere: "
                 + ", ".join(f"{f['input']} {f['gradient']:.4g} vs {f['monte_carlo']:.4g}" for f in far))
    return text


def write_parquet(path, study: Study, merged: Merged) -> None:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:  # pragma: no cover - an optional dependency
        raise RuntimeError("samples.parquet needs pyarrow: pip install 'jaxauv[robustness]'") from None

    from ..io import atomic_write

    rows = merged.have
    idx = np.flatnonzero(rows)
    fails = failure_table(study, merged.metrics[rows])
    cols = {"run": pa.array(idx), "role": pa.array(merged.role[rows])}
    for j, c in enumerate(study.spread.columns()):
        cols[f"in.{c}"] = pa.array(merged.values[rows, j])
    for j, c in enumerate(study.metric_names):
        cols[c] = pa.array(merged.metrics[rows, j])
    for mode in FAILURE_MODES:
        cols[f"fail.{mode}"] = pa.array(fails[mode])
    status = ["+".join(k for k in FAILURE_MODES if fails[k][i]) or "ok" for i in range(len(idx))]
    cols["status"] = pa.array(status)
    sink = pa.BufferOutputStream()
    pq.write_table(pa.table(cols), sink)
    atomic_write(path, sink.getvalue().to_pybytes())


def write_outputs(out, study: Study, merged: Merged, summary: dict, *, figures=True) -> list[str]:
    """summary.json, envelopes.json, samples.parquet and the figures; returns the paths written."""
    from ..io import atomic_write

    written = []
    p = os.path.join(out, "summary.json")
    atomic_write(p, json.dumps(summary, indent=2, allow_nan=False) + "\n")
    written.append(p)
    env = envelopes(study, merged)
    p = os.path.join(out, "envelopes.json")
    atomic_write(p, json.dumps(env, allow_nan=False) + "\n")
    written.append(p)
    p = os.path.join(out, "samples.parquet")
    write_parquet(p, study, merged)
    written.append(p)
    if figures:
        written += write_figures(out, study, merged, summary, env)
    return written


def traces(study: Study, merged: Merged, runs: list[int]):
    """Subsampled signals (len(runs) + 1, T, 5) of the nominal sample (run 0's noise) and the given runs."""
    vals = np.concatenate([study.nominal[None], merged.values[runs]])
    noise = np.array([_noise_of(study, 0)] + [_noise_of(study, r) for r in runs])
    _, sig = study.evaluate(vals, noise)
    return sig


def _noise_of(study, run):
    return int(sampling.design(study.spread, study.spec.n_base, run, run + 1)[3][0])


def write_figures(out, study: Study, merged: Merged, summary: dict, env: dict) -> list[str]:
    from ..io import atomic_write
    from ..plotting import _plt, _png

    plt = _plt()
    written = []
    rows = stats_rows(study, merged)
    # histograms
    names = ["min_wall_clearance_m", "pump_activity_pct"] + [f"{a}.settling_time_s" for a in study.stepped] + \
        [f"{a}.overshoot_pct" for a in study.stepped]
    cols = 4
    nrow = -(-len(names) // cols)
    fig, axes = plt.subplots(nrow, cols, figsize=(4 * cols, 2.8 * nrow))
    for ax, name in zip(np.ravel(axes), names):
        v = merged.column(name)[rows]
        v = v[np.isfinite(v)]
        if v.size:
            ax.hist(v, bins=40)
        ax.set_title(f"{name} ({v.size} finite)", fontsize=8)
    for ax in np.ravel(axes)[len(names):]:
        ax.axis("off")
    fig.tight_layout()
    p = os.path.join(out, "histograms.png")
    atomic_write(p, _png(fig))
    written.append(p)
    # envelopes with the nominal and worst traces
    worst = worst_indices(study, merged, 1)
    sig = traces(study, merged, worst)
    t = np.asarray(env["t_s"])
    fig, axes = plt.subplots(len(study.stepped), 1, figsize=(9, 2.4 * len(study.stepped)), sharex=True,
                             squeeze=False)
    for ax, a in zip(axes[:, 0], study.stepped):
        e = env["axes"][a]
        g = lambda k: np.array([np.nan if v is None else v for v in e[k]])  # noqa: E731
        ax.fill_between(t, g("p1"), g("p99"), alpha=0.2, label="1-99 %")
        ax.fill_between(t, g("p5"), g("p95"), alpha=0.35, label="5-95 %")
        ax.plot(t, g("p50"), "k-", lw=1, label="median")
        k = AXES.index(a)
        ax.plot(t, sig[0, :, k], "g--", lw=1, label="nominal")
        if len(sig) > 1:
            ax.plot(t, sig[1, :, k], "r-", lw=1, label=f"worst (run {worst[0]})")
        ax.set_ylabel(f"{a} [{e['unit']}]")
        ax.grid(True, alpha=0.3)
    axes[0, 0].legend(fontsize=7, loc="best")
    axes[-1, 0].set_xlabel("t [s]")
    fig.tight_layout()
    p = os.path.join(out, "envelopes.png")
    atomic_write(p, _png(fig))
    written.append(p)
    # the pipe cross-section with the hull's ends at each run's closest approach
    r_pipe = float(np.asarray(study.base.scenario.pipe.diameter)) / 2
    r_hull = float(np.asarray(study.base.vehicle.radius))
    half = float(np.asarray(study.base.vehicle.length)) / 2

    def ends(i):
        y, z = merged.column("y_at_min_clearance_m")[i], merged.column("z_at_min_clearance_m")[i]
        th, ps = np.radians(merged.column("pitch_at_min_clearance_deg")[i]), np.radians(
            merged.column("yaw_at_min_clearance_deg")[i])
        dy, dz = half * np.sin(ps) * np.cos(th), -half * np.sin(th)  # body x axis in NED, times l/2
        return (y + dy, z + dz), (y - dy, z - dz)

    (ny, nz), (ty, tz) = ends(rows)
    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    th = np.linspace(0, 2 * np.pi, 200)
    ax.plot(r_pipe * np.cos(th), r_pipe * np.sin(th), "k-", lw=1.5, label="pipe wall")
    ax.plot((r_pipe - r_hull) * np.cos(th), (r_pipe - r_hull) * np.sin(th), "k:", lw=0.8,
            label="limit of a hull end's centre")
    ax.scatter(ny, nz, s=4, alpha=0.4, label="nose at closest approach")
    ax.scatter(ty, tz, s=4, alpha=0.4, label="tail at closest approach")
    if worst:
        for (ey, ez), lab in zip(ends(worst[0]), ("nose", "tail")):
            ax.plot(ey + r_hull * np.cos(th), ez + r_hull * np.sin(th), "r-", lw=1)
        ax.plot([], [], "r-", label=f"hull ends, run {worst[0]}")
    ax.set_aspect("equal")
    ax.invert_yaxis()  # z down
    ax.set_xlabel("y [m] (starboard)")
    ax.set_ylabel("z [m] (down)")
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    p = os.path.join(out, "cross_section.png")
    atomic_write(p, _png(fig))
    written.append(p)
    # sensitivity chart
    sens = summary["sensitivity_spearman"]
    mnames = [n for n in names if n in sens]
    inputs = study.spread.columns()
    grid = np.array([[np.nan if sens[m][c] is None else sens[m][c] for c in inputs] for m in mnames])
    fig, ax = plt.subplots(figsize=(max(6, 0.3 * len(inputs) + 3), 0.4 * len(mnames) + 2))
    im = ax.imshow(grid, cmap="RdBu_r", vmin=-1, vmax=1, aspect="auto")
    ax.set_xticks(range(len(inputs)), inputs, rotation=90, fontsize=6)
    ax.set_yticks(range(len(mnames)), mnames, fontsize=7)
    fig.colorbar(im, ax=ax, label="Spearman rank correlation")
    fig.tight_layout()
    p = os.path.join(out, "sensitivity.png")
    atomic_write(p, _png(fig))
    written.append(p)
    return written
