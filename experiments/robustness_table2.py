"""Robustness of the recommended and the paper's Table VI gains over the Table II spread.

    python experiments/robustness_table2.py [--samples 256] [--chunk 128] [--out DIR] [--duration 60]
        [--scheduler local:2] [--json]

Both Table IV command sets (the built-in scenarios: 60 s, -0.05 m/s current,
sensors on) run over ``experiments/spreads/table2.toml`` (every Table II
coefficient over the spread between the coefficient sets, mass, BG, jet
geometry, pump degradation and stuck-off pumps, current and its turbulence,
sensor noise, dropouts, spikes and mounting errors, start offsets), once per
gains.  Prints, per gains and command set, how often each failure mode occurs
(exact 95 % intervals), the inputs that drive the wall clearance and the
settling, and the worst run.  Same samples (same design and noise) for both
gains, so the comparison is paired.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from importlib import resources

HERE = os.path.dirname(os.path.abspath(__file__))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=256)
    p.add_argument("--chunk", type=int, default=128)
    p.add_argument("--out", default=None, help="directory for the studies (default: a temporary one)")
    p.add_argument("--spread", default=os.path.join(HERE, "spreads", "table2.toml"))
    p.add_argument("--duration", type=float, default=None, help="shorten the 60 s runs (for a quick look)")
    p.add_argument("--scheduler", default=None)
    p.add_argument("--json", action="store_true")
    p.add_argument("--host-devices", type=int, default=1, help="XLA CPU devices in-process (default 1)")
    args = p.parse_args(argv)
    if not args.scheduler:
        from jaxauv.robustness.cli import _host_devices
        _host_devices(args.host_devices)

    import jaxauv
    from jaxauv.robustness import report
    from jaxauv.robustness.engines import make_engine
    from jaxauv.robustness.study import run_study, spec_from_files

    out = args.out or tempfile.mkdtemp(prefix="robustness_table2_")
    gains = {"recommended": jaxauv.recommended_gains(), "paper Table VI": jaxauv.paper_gains()}
    results = {}
    engine = make_engine(args.scheduler)
    try:
        for set_name in ("table4_set1", "table4_set2"):
            scen = str(resources.files("jaxauv") / "data" / f"{set_name}.toml")
            if args.duration:
                text = open(scen).read().replace("duration_s = 60.0", f"duration_s = {args.duration}")
                scen = os.path.join(out, f"{set_name}_{args.duration:g}s.toml")
                os.makedirs(out, exist_ok=True)
                with open(scen, "w") as fh:
                    fh.write(text)
            for g_name, g in gains.items():
                spec = spec_from_files(scen, args.spread, g, args.samples, args.chunk)
                d = os.path.join(out, f"{set_name}_{g_name.split()[0]}")
                study, merged = run_study(spec, d, engine=engine, resume=os.path.exists(d), progress=not args.json)
                summary = report.summarise(study, merged, engine=engine.name)
                report.write_outputs(d, study, merged, summary, figures=False)
                results[(set_name, g_name)] = summary
    finally:
        if hasattr(engine, "close"):
            engine.close()

    rows = []
    for (set_name, g_name), s in results.items():
        f = s["failure"]
        why = {m: f[m]["count"] for m in ("wall_contact", "not_settled", "nonfinite", "controller_faults")}
        sens = s["sensitivity_spearman"]
        drivers = {}
        for metric in ["min_wall_clearance_m"] + [f"{a}.settling_time_s" for a in s["stepped_axes"]]:
            top = sorted(((k, v) for k, v in (sens.get(metric) or {}).items() if v is not None),
                         key=lambda kv: -abs(kv[1]))[:3]
            drivers[metric] = top
        # which stepped axes fail to settle, and how often
        unsettled = {}
        for a in s["stepped_axes"]:
            e = s["percentiles"][f"{a}.settling_time_s"]
            unsettled[a] = s["runs_in_statistics"] - e["finite"]
        rows.append({"set": set_name, "gains": g_name, "runs": s["runs_in_statistics"],
                     "failure_probability": f["any"]["probability"], "ci95": f["any"]["ci95"], "modes": why,
                     "never_settled_by_axis": unsettled, "drivers": drivers,
                     "min_wall_clearance_p1_m": s["percentiles"]["min_wall_clearance_m"]["p5"],
                     "worst": s["worst"][0] if s["worst"] else None, "runs_per_s": s["runs_per_s"]})
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    print(f"{'set':12s} {'gains':16s} {'runs':>5s} {'P(fail)':>8s} {'95 % interval':>18s}  modes")
    for r in rows:
        lo, hi = r["ci95"]
        modes = ", ".join(f"{k} {v}" for k, v in r["modes"].items() if v)
        print(f"{r['set']:12s} {r['gains']:16s} {r['runs']:5d} {r['failure_probability']:8.3f} "
              f"[{lo:.3f}, {hi:.3f}]  {modes or 'none'}")
    print()
    for r in rows:
        print(f"{r['set']} / {r['gains']}: never settled per axis {r['never_settled_by_axis']}; "
              f"clearance p5 {r['min_wall_clearance_p1_m']:.4f} m")
        for metric, top in r["drivers"].items():
            print(f"    {metric:26s} " + ", ".join(f"{k} {v:+.2f}" for k, v in top))
        if r["worst"]:
            w = r["worst"]
            print(f"    worst run {w['index']}: clearance {w['metrics']['min_wall_clearance_m']:.4f} m, "
                  f"failures {','.join(w['failures']) or 'none'}")
    print(f"\nstudies in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
