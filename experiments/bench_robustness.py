"""Benchmark: robustness-study throughput in-process and on a 2-worker local Dask cluster, and peak memory.

    python experiments/bench_robustness.py [--samples 4096] [--chunk 1024] [--workers 2] [--duration 60] [--json]

The study is the Table IV set-1 closed loop (60 s, sensors on, -0.05 m/s
current) over ``experiments/spreads/table2.toml``.  Each engine first runs a
warm-up chunk (the compile: reported as ``compile_s``), then the timed study
of ``--samples`` runs into a fresh directory (files written, as a real study
does).  Figures:

* ``runs_per_s``: runs / wall time of the timed study, per engine;
* ``plant_steps_per_s``: runs/s x plant steps per run (the closed loop with
  the sensor chain, controller, perturbation and metrics included);
* ``peak_rss_mb``: the largest resident set of the driver (in-process) and of
  any worker (Dask), from ``getrusage``;
* ``extrapolated_1e5_s``: 1e5 runs at the measured rate plus one compile;
* ``runs_per_cpu_s``: runs per CPU second of the process (workers' for Dask):
  on a shared machine the wall-clock rate depends on the other load, this
  much less (times the core count it bounds an idle machine's rate).

The in-process engine uses ``--host-devices`` XLA CPU devices (default: the
core count), set before JAX starts.  Same samples on both engines; their
metrics are checked equal to the bit.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def _args(argv):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=4096)
    p.add_argument("--chunk", type=int, default=1024)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--host-devices", type=int, default=os.cpu_count() or 1)
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--spread", default=os.path.join(HERE, "spreads", "table2.toml"))
    p.add_argument("--skip-dask", action="store_true")
    p.add_argument("--skip-baseline", action="store_true")
    p.add_argument("--json", action="store_true")
    return p.parse_args(argv)


def _rss_mb():
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _cpu_s():
    """CPU seconds of this process so far (user + system, all threads)."""
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def main(argv=None):
    args = _args(argv)
    from jaxauv._util import request_host_devices
    request_host_devices(args.host_devices)
    from importlib import resources

    import jax
    import jax.numpy as jnp
    import numpy as np

    import jaxauv
    from jaxauv.robustness.engines import Dask, InProcess
    from jaxauv.robustness.study import get_study, run_study, spec_from_files

    tmp = tempfile.mkdtemp(prefix="bench_robustness_")
    # a persistent compilation cache, so the Dask workers load what the driver compiled (outside the timing
    # either way; it only shortens the run)
    jax.config.update("jax_compilation_cache_dir", os.path.join(tmp, "xla_cache"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    scen = str(resources.files("jaxauv") / "data" / "table4_set1.toml")
    if args.duration != 60.0:
        text = open(scen).read().replace("duration_s = 60.0", f"duration_s = {args.duration}")
        scen = os.path.join(tmp, "scenario.toml")
        with open(scen, "w") as fh:
            fh.write(text)
    spec = spec_from_files(scen, args.spread, jaxauv.recommended_gains(), args.samples, args.chunk)
    study = get_study(spec)
    steps_per_run = study.ticks * study.base.scenario.substeps
    out = {"platform": platform.platform(), "device": str(jax.devices()[0].device_kind),
           "xla_devices": len(jax.local_devices()), "samples": args.samples, "chunk": args.chunk,
           "duration_s": args.duration, "plant_steps_per_run": steps_per_run}

    engine = InProcess()
    t0 = time.perf_counter()
    list(engine.run(spec, range(min(len(engine.devices), study.n_chunks))))  # compile on every device
    out["in_process_compile_s"] = time.perf_counter() - t0
    t0, c0 = time.perf_counter(), _cpu_s()
    _, merged = run_study(spec, os.path.join(tmp, "inproc"), engine=engine, progress=not args.json)
    dt, cpu = time.perf_counter() - t0, _cpu_s() - c0
    rate = args.samples / dt
    out["in_process"] = {"wall_s": dt, "cpu_s": cpu, "runs_per_s": rate, "plant_steps_per_s": rate * steps_per_run,
                         "runs_per_cpu_s": args.samples / cpu,
                         "peak_rss_mb": _rss_mb(),
                         "extrapolated_1e5_s": 1e5 / rate + out["in_process_compile_s"]}
    if not args.skip_baseline:
        # the bare batched rollout of the nominal scenario (no perturbation, no metrics), one device,
        # one call of a chunk's size: what the study's machinery adds shows against it
        base = study.base
        batch = jax.tree.map(lambda x: jnp.broadcast_to(x, (args.chunk,) + x.shape), base.scenario)
        keys = jax.random.split(jax.random.key(0), args.chunk)
        jaxauv.simulate_batch(base.vehicle, base.gains, batch, keys=keys, in_axes=(None, None, 0)).eta.block_until_ready()
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            jaxauv.simulate_batch(base.vehicle, base.gains, batch, keys=keys,
                                  in_axes=(None, None, 0)).eta.block_until_ready()
            times.append(time.perf_counter() - t0)
        brate = args.chunk / float(np.median(times))
        out["bare_batched_rollout_one_device"] = {"runs_per_s": brate, "plant_steps_per_s": brate * steps_per_run,
                                                  "median_of": len(times)}
    if not args.skip_dask:
        with Dask(f"local:{args.workers}") as dask:
            def warm(s=spec):
                from jaxauv.robustness.study import get_study as g
                g(s).run_chunk(0)
                return True
            t0 = time.perf_counter()
            dask.client.run(warm)  # every worker compiles once, outside the timing
            out["dask_compile_s"] = time.perf_counter() - t0
            def cpu():
                import resource
                r = resource.getrusage(resource.RUSAGE_SELF)
                return r.ru_utime + r.ru_stime
            w0 = sum(dask.client.run(cpu).values())
            t0 = time.perf_counter()
            _, dmerged = run_study(spec, os.path.join(tmp, "dask"), engine=dask, progress=not args.json)
            dt = time.perf_counter() - t0
            wcpu = sum(dask.client.run(cpu).values()) - w0

            def rss():
                import resource
                return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
            worker_rss = max(dask.client.run(rss).values())
        drate = args.samples / dt
        out["dask"] = {"workers": args.workers, "wall_s": dt, "workers_cpu_s": wcpu, "runs_per_s": drate,
                       "runs_per_worker_cpu_s": args.samples / wcpu,
                       "plant_steps_per_s": drate * steps_per_run, "peak_worker_rss_mb": worker_rss,
                       "ratio_to_in_process": drate / rate,
                       "same_bits_as_in_process": bool(np.array_equal(dmerged.metrics, merged.metrics,
                                                                      equal_nan=True))}
    shutil.rmtree(tmp, ignore_errors=True)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for k, v in out.items():
            print(f"{k}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
