"""Benchmark: plain-NumPy per-step closed loop vs jaxauv (single and batched) vs one controller step.

    python experiments/bench_rollout.py [--batch 2048] [--repeats 5] [--host-devices 2] [--json]
    python experiments/bench_rollout.py --levers base,nowall,batch=4096 [--batch 2048] [--json]

* NumPy: the float64 oracle of tests/numpy_oracle.py (a Python loop over
  ticks and RK4 steps), run for a short horizon (``--numpy-duration``, 5 s =
  500 RK4 steps) because it is slow; steps/s extrapolates linearly.
* JAX single: ``jax.jit(rollout)`` of the 60 s Table IV configuration-1
  scenario (600 ticks x 10 RK4 substeps = 6000 plant steps), AOT-compiled
  (``compile_s`` is lower + compile), then the median of ``--repeats`` calls.
* JAX batched: ``jax.jit(jax.vmap(rollout))`` over ``--batch`` scenarios with
  different setpoints (seeded, around config 1), once on one XLA CPU device
  and once with the batch sharded over ``--host-devices`` (default 2, one per
  core; set before jax is imported), returning the full
  Trajectory of every scenario; steps/s = batch * 6000 / median time over
  ``--batch-repeats`` calls (the compiled function is called directly, no
  extra warm-up call, because one call at batch 4096 takes tens of seconds
  on a 2-core CPU).
* Sensor chain: the same batched rollout with the sensor chain on, with and
  without the attitude filter; its added time (``sensor_chain_added_time_pct``)
  is the median over ``--overhead-rounds`` rounds of alternating calls
  (plain, sensors, sensors without the filter) of the per-round time ratio.
* Compile options: the batched rollouts compile with
  ``jaxauv._util.batch_compiler_options()`` (what ``simulate_batch`` and the
  robustness study use: 512-bit vectors on an AVX-512 CPU);
  ``batch_compiler_options_speedup`` is the median, over the same alternating
  rounds, of the time of the plain batched rollout compiled with XLA's
  defaults over its time with the options.
* controller_step: called from Python on one state, ``block_until_ready``
  after each call; median and p99 over ``--controller-calls`` calls, through
  ``jaxauv.controller.compile_controller`` (parameters baked in, AOT, flat
  arrays; the JSON figure), and through plain ``jax.jit`` / ``eqx.filter_jit``
  (shown in the table).

* ``--levers base,nomat,before,nowall,batch=B,xla-default,xla:OPT=V+OPT=V``: only the batched rollout, one
  compile per lever, then ``--lever-rounds`` rounds of alternating calls
  (every lever sees the same load), medians and ratios to the first lever,
  and whether each lever's final states equal the first's to the bit.

JAX runs in its default float32; the NumPy oracle runs in float64.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time

from jaxauv._util import host_devices_arg, request_host_devices  # noqa: E402  (starts no backend)

_N_HOST = host_devices_arg(sys.argv[1:], default=2)
request_host_devices(_N_HOST)  # --host-devices must act before the backend starts (XLA reads XLA_FLAGS once)

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import Mesh, NamedSharding, PartitionSpec  # noqa: E402

import jaxauv  # noqa: E402
from jaxauv._util import batch_compiler_options  # noqa: E402
from jaxauv.controller import compile_controller, controller_init, controller_step  # noqa: E402
from jaxauv.sensors import make_sensors  # noqa: E402
from jaxauv.sonar import make_pipe  # noqa: E402
from jaxauv.simulate import controller_for
from jaxauv.sensors import perfect_measurement
from jaxauv.plant import plant_init

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
from numpy_oracle import oracle_rollout  # noqa: E402

SETPOINT = [0.0, 0.1, -0.1, math.radians(10.0), math.radians(5.0)]  # Table IV, config 1
CURRENT = [-0.05, 0.0, 0.0]
def _gains():
    return jaxauv.recommended_gains()


def _timed(fn, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return times


def bench_numpy(vehicle, gains, duration, repeats):
    scenario = jaxauv.make_scenario(SETPOINT, current=CURRENT, duration=duration)
    steps = scenario.ticks * scenario.substeps
    times = _timed(lambda: oracle_rollout(vehicle, gains, scenario), repeats)
    med = float(np.median(times))
    return dict(steps=steps, median_s=med, steps_per_s=steps / med)


def bench_single(vehicle, gains, scenario, repeats):
    steps = scenario.ticks * scenario.substeps
    t0 = time.perf_counter()
    # skip_far: what jaxauv.simulate runs for one vehicle (the wall contact only near the wall)
    compiled = jax.jit(lambda v, g, s: jaxauv.rollout(v, g, s, skip_far=True)).lower(vehicle, gains, scenario).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(vehicle, gains, scenario))  # first execution, not timed
    times = _timed(lambda: jax.block_until_ready(compiled(vehicle, gains, scenario)), repeats)
    med = float(np.median(times))
    return dict(steps=steps, compile_s=compile_s, median_s=med, steps_per_s=steps / med)


def batch_setpoints(batch, seed=0):
    """(batch, 5) setpoints spread around config 1 (surge 0..0.1 m/s, +-0.2 m, +-20 deg)."""
    rng = np.random.default_rng(seed)
    lo = np.array([0.0, -0.2, -0.2, -math.radians(20.0), -math.radians(20.0)])
    hi = np.array([0.1, 0.2, 0.2, math.radians(20.0), math.radians(20.0)])
    sp = rng.uniform(lo, hi, size=(batch, 5))
    sp[0] = SETPOINT
    return jnp.asarray(sp, jnp.result_type(float))


def bench_batched(vehicle, gains, scenario, batch, repeats, devices=1, sensors=False, attitude_filter=True,
                  compiler_options=None, sensor_arrays=False):
    """jit(vmap(rollout)); with devices > 1 the batch axis is sharded over host devices
    (one XLA CPU device per core runs its half single-threaded, instead of splitting
    every small kernel across threads)."""
    steps = scenario.ticks * scenario.substeps
    setpoints = batch_setpoints(batch)
    if devices > 1:
        mesh = Mesh(np.array(jax.devices()[:devices]), ("batch",))
        setpoints = jax.device_put(setpoints, NamedSharding(mesh, PartitionSpec("batch")))

    keys = jax.random.split(jax.random.key(0), batch)
    if devices > 1:
        keys = jax.device_put(keys, NamedSharding(mesh, PartitionSpec("batch")))
    if sensors:
        scenario = eqx.tree_at(lambda s: (s.sensors, s.pipe), scenario,
                               (make_sensors(attitude_filter=attitude_filter), make_pipe(0.8)),
                               is_leaf=lambda x: x is None)

    def one(sp, key):  # the batched plant layout, as jaxauv.simulate_batch uses it
        return jaxauv.rollout(vehicle, gains, eqx.tree_at(lambda s: s.setpoint, scenario, sp), vectorised=True,
                              key=key, _sensor_arrays=sensor_arrays)

    if compiler_options is None:  # what jaxauv.simulate_batch and the robustness study compile with
        compiler_options = batch_compiler_options()
    t0 = time.perf_counter()
    compiled = jax.jit(jax.vmap(one)).lower(setpoints, keys).compile(compiler_options=compiler_options)
    compile_s = time.perf_counter() - t0
    outs = []

    cpu = []

    def run():
        c0 = time.process_time()
        out = jax.block_until_ready(compiled(setpoints, keys))
        cpu.append(time.process_time() - c0)
        outs.append(out)
        if len(outs) > 1:
            outs.pop(0)

    times = _timed(run, repeats)
    med = float(np.median(times))
    traj = outs[-1]
    # a real batch: the scenarios differ
    spread = float(jnp.max(jnp.std(traj.eta[:, -1, :], axis=0)))
    return dict(steps=steps, batch=batch, compile_s=compile_s, median_s=med, times=times,
                cores_used=float(np.sum(cpu) / np.sum(times)),
                steps_per_cpu_s=batch * steps / float(np.median(cpu)),
                steps_per_s=batch * steps / med, final_eta_spread=spread,
                call=lambda: jax.block_until_ready(compiled(setpoints, keys)))


def bench_levers(vehicle, gains, scenario, batch, rounds, devices, levers):
    """Throughput levers side by side in this process: each lever compiled once, then ``rounds`` rounds of
    alternating calls (so every lever sees the same load); steps/s from each lever's median call.

    Levers: ``base``; ``nowall`` (open water: what the wall costs); ``batch=B``
    (another batch size); ``sensors`` (the sensor chain on, its batched layout); ``sensors-arrays`` (the chain on the per-vehicle arrays
    inside the batch, the layout before); ``sensors-jaxbits`` (the chain drawing its
    noise words with ``jax.random.bits`` instead of its unrolled hash); ``nomat`` (the plant without its stored shared
    values, ``jaxauv._util.materialise``); ``before`` (nomat and xla-default
    together); ``xla-default`` (compiled without the batch's compile
    options); ``xla:OPT=V+OPT=V`` (compiled with exactly these XLA options).  Each lever's final states are compared with the
    first's where the batch is the same (``same_bits_as_first``).
    """
    calls, info = {}, {}
    for lever in levers:
        sc, b, opts = scenario, batch, None
        if lever == "xla-default":  # no compile options: XLA's defaults (256-bit vectors on a CPU)
            opts = {}
        elif lever.startswith("xla:"):  # these XLA options only, e.g. xla:xla_cpu_prefer_vector_width=512
            opts = dict(kv.split("=", 1) for kv in lever[4:].split("+"))
            opts = {k: {"true": True, "false": False}.get(v, int(v) if v.lstrip("-").isdigit() else v)
                    for k, v in opts.items()}
        elif lever == "nomat":  # the plant's shared values left to XLA's fusion (recomputed in every loop)
            pass
        elif lever == "before":  # both: nomat compiled with XLA's defaults (the plant of the 3.7e6 row)
            opts = {}
        elif lever == "nowall":
            sc = eqx.tree_at(lambda s: s.pipe.wall, scenario, None, is_leaf=lambda x: x is None)
        elif lever.startswith("batch="):
            b = int(lever.split("=", 1)[1])
        elif lever not in ("base", "sensors", "sensors-jaxbits", "sensors-arrays"):
            raise SystemExit(f"--levers: unknown lever {lever!r} (base, nomat, before, nowall, batch=B, xla-default, "
                             f"xla:OPT=V[+OPT=V], sensors, sensors-jaxbits, sensors-arrays)")
        if lever in ("nomat", "before"):
            import jaxauv.dynamics as dyn, jaxauv.plant as pl, jaxauv.wall as wl
            saved = pl.materialise
            pl.materialise = dyn.materialise = wl.materialise = lambda tree, like: tree
            try:
                r = bench_batched(vehicle, gains, sc, b, 1, devices=devices, compiler_options=opts)
            finally:
                pl.materialise = dyn.materialise = wl.materialise = saved
        elif lever == "sensors-jaxbits":  # the chain with its noise words from jax.random.bits (rolled hash)
            import jaxauv.sensors as sn
            saved = sn._random_bits
            sn._random_bits = lambda key, shape: jax.random.bits(key, shape, jnp.uint32)
            try:
                r = bench_batched(vehicle, gains, sc, b, 1, devices=devices, sensors=True)
            finally:
                sn._random_bits = saved
        else:
            r = bench_batched(vehicle, gains, sc, b, 1, devices=devices, compiler_options=opts,
                              sensors=lever.startswith("sensors"), sensor_arrays=lever == "sensors-arrays")
        calls[lever] = r["call"]
        info[lever] = dict(batch=b, compile_s=r["compile_s"], times=[], cpu_times=[])
    finals = {}
    for _ in range(rounds):
        for lever, call in calls.items():
            t0, c0 = time.perf_counter(), time.process_time()
            out = call()
            info[lever]["times"].append(time.perf_counter() - t0)
            info[lever]["cpu_times"].append(time.process_time() - c0)  # steadier than wall time on a shared machine
            finals[lever] = np.asarray(out.eta[:, -1, :])
    steps = scenario.ticks * scenario.substeps
    ref = finals[levers[0]]
    for lever in levers:
        e = info[lever]
        e["median_s"] = float(np.median(e["times"]))
        e["median_cpu_s"] = float(np.median(e["cpu_times"]))
        e["steps_per_s"] = e["batch"] * steps / e["median_s"]
        e["ratio_to_first"] = e["steps_per_s"] / (info[levers[0]]["batch"] * steps / info[levers[0]]["median_s"])
        if e["batch"] == info[levers[0]]["batch"]:
            e["same_bits_as_first"] = bool(np.array_equal(finals[lever], ref))
    return info


def interleaved_overheads(base, others, rounds):
    """Median over ``rounds`` of (time of each of ``others`` / time of ``base``) - 1, calls alternating.

    The sensor chain's cost is a ratio of two rollouts; timed in separate
    blocks it moved by +-20 points with the machine's load, while in
    alternating calls both see the same load.
    """
    ratios = {name: [] for name in others}
    for _ in range(rounds):
        t0 = time.perf_counter()
        base()
        t_base = time.perf_counter() - t0
        for name, call in others.items():
            t0 = time.perf_counter()
            call()
            ratios[name].append((time.perf_counter() - t0) / t_base - 1.0)
    return {name: dict(median_pct=100.0 * float(np.median(r)), pct=[100.0 * x for x in r])
            for name, r in ratios.items()}


def bench_controller(vehicle, gains, scenario, calls):
    params = controller_for(vehicle, gains, scenario)
    state = controller_init(params)
    meas = perfect_measurement(plant_init(vehicle, scenario.eta0, scenario.nu0))
    sp = scenario.setpoint
    out = {}
    for name, jitted in (("jax.jit", jax.jit(controller_step)), ("eqx.filter_jit", eqx.filter_jit(controller_step))):
        for _ in range(20):  # compile and warm up
            jax.block_until_ready(jitted(params, state, sp, meas))
        times = _timed(lambda: jax.block_until_ready(jitted(params, state, sp, meas)), calls)
        us = np.asarray(times) * 1e6
        out[name] = dict(median_us=float(np.median(us)), p99_us=float(np.percentile(us, 99)))
    fast = compile_controller(params, state)  # params baked in, flat arrays: what a host loop uses
    for _ in range(20):
        jax.block_until_ready(fast(state, sp, meas))
    times = _timed(lambda: jax.block_until_ready(fast(state, sp, meas)), calls)
    us = np.asarray(times) * 1e6
    out["compile_controller"] = dict(median_us=float(np.median(us)), p99_us=float(np.percentile(us, 99)))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=2048,
                    help="scenarios in the vmapped rollout (default 2048: faster per step than 4096, docs/model.md §11)")
    ap.add_argument("--repeats", type=int, default=5, help="timed runs for NumPy and single JAX (median)")
    ap.add_argument("--batch-repeats", type=int, default=3, help="timed runs of the batched rollout (median)")
    ap.add_argument("--overhead-rounds", type=int, default=5,
                    help="alternating rounds (plain, sensors, sensors without the attitude filter) for the "
                         "sensor chain's added time (median of the per-round ratios)")
    ap.add_argument("--numpy-duration", type=float, default=5.0, help="horizon of the NumPy run [s]")
    ap.add_argument("--controller-calls", type=int, default=2000)
    ap.add_argument("--host-devices", type=int, default=_N_HOST,
                    help="XLA CPU devices to shard the batch over (default 2, one per core; 1 = plain vmap)")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    ap.add_argument("--levers", help="only compare throughput levers side by side, comma-separated, the first "
                                     "the reference: base, nomat, before, nowall, batch=B, xla-default, xla:OPT=V[+OPT=V] "
                                     "(e.g. base,nowall,batch=4096)")
    ap.add_argument("--lever-rounds", type=int, default=5, help="alternating rounds for --levers (median)")
    args = ap.parse_args(argv)
    if args.levers:
        load_start = os.getloadavg()
        n_dev = min(args.host_devices, len(jax.devices()))
        scenario = jaxauv.make_scenario(SETPOINT, current=CURRENT, duration=60.0)
        info = bench_levers(jaxauv.paper_vehicle(), _gains(), scenario, args.batch, args.lever_rounds, n_dev,
                            args.levers.split(","))
        result = {"levers": info, "host_devices": n_dev,
                  "load_average_1min": [load_start[0], os.getloadavg()[0]]}
        print(json.dumps(result) if args.json else json.dumps(result, indent=2))
        return result

    t_start = time.perf_counter()
    load_start = os.getloadavg()
    vehicle = jaxauv.paper_vehicle()
    gains = _gains()
    scenario = jaxauv.make_scenario(SETPOINT, current=CURRENT, duration=60.0)

    npy = bench_numpy(vehicle, gains, args.numpy_duration, args.repeats)
    single = bench_single(vehicle, gains, scenario, args.repeats)
    ctrl = bench_controller(vehicle, gains, scenario, args.controller_calls)
    n_dev = min(args.host_devices, len(jax.devices()))
    batched = bench_batched(vehicle, gains, scenario, args.batch, args.batch_repeats, devices=n_dev)
    batched_vmap = (bench_batched(vehicle, gains, scenario, args.batch, args.batch_repeats) if n_dev > 1
                    else batched)
    batched_sensors = bench_batched(vehicle, gains, scenario, args.batch, args.batch_repeats, devices=n_dev,
                                    sensors=True)
    batched_raw_attitude = bench_batched(vehicle, gains, scenario, args.batch, args.batch_repeats, devices=n_dev,
                                         sensors=True, attitude_filter=False)
    others = {"sensors": batched_sensors["call"], "raw_attitude": batched_raw_attitude["call"]}
    options = batch_compiler_options()
    if options:  # the same rollout compiled with XLA's defaults, timed in the same alternating rounds
        batched_default = bench_batched(vehicle, gains, scenario, args.batch, args.batch_repeats, devices=n_dev,
                                        compiler_options={})
        others["xla_default"] = batched_default["call"]
    overhead = interleaved_overheads(batched["call"], others, args.overhead_rounds)
    total_s = time.perf_counter() - t_start
    load_end = os.getloadavg()

    result = {
        "numpy_steps_per_s": npy["steps_per_s"],
        "jax_single_steps_per_s": single["steps_per_s"],
        "jax_batched_steps_per_s": batched["steps_per_s"],
        # per CPU second of this process: less sensitive to other load (times the cores it bounds an idle rate)
        "jax_batched_steps_per_cpu_s": batched["steps_per_cpu_s"],
        "batch": args.batch,
        "controller_step_median_us": ctrl["compile_controller"]["median_us"],
        "controller_step_p99_us": ctrl["compile_controller"]["p99_us"],
        "compile_s": single["compile_s"],
        "jax_batched_vmap_one_device_steps_per_s": batched_vmap["steps_per_s"],
        "host_devices": n_dev,
        "controller_step_jit_median_us": ctrl["jax.jit"]["median_us"],
        "numpy_over_jax_batched_ratio": batched["steps_per_s"] / npy["steps_per_s"],
        "jax_batched_sensors_steps_per_s": batched_sensors["steps_per_s"],
        "sensor_chain_added_time_pct": overhead["sensors"]["median_pct"],
        "sensor_chain_without_attitude_filter_added_time_pct": overhead["raw_attitude"]["median_pct"],
        "sensor_chain_added_time_pct_rounds": overhead["sensors"]["pct"],
        "batch_compiler_options": options,
        # time of the batched rollout compiled with XLA's defaults over its time with the options (1.0: none)
        "batch_compiler_options_speedup": (1.0 + overhead["xla_default"]["median_pct"] / 100.0) if options else 1.0,
        "batch_compiler_options_speedup_rounds": ([1.0 + x / 100.0 for x in overhead["xla_default"]["pct"]]
                                                  if options else []),
        "load_average_1min": [load_start[0], load_end[0]],
    }
    if args.json:
        print(json.dumps(result))
        return result

    steps60 = scenario.ticks * scenario.substeps
    dev = jax.devices()[0]
    print(f"jaxauv rollout benchmark  |  jax {jax.__version__} on {dev.platform} ({dev.device_kind}), "
          f"{os.cpu_count()} CPUs, {platform.processor() or platform.machine()}")
    print(f"scenario: Table IV config 1, 60 s = {scenario.ticks} ticks x {scenario.substeps} RK4 substeps "
          f"= {steps60} plant steps; JAX {jnp.result_type(float)}, NumPy float64")
    print()
    print(f"{'implementation':<34}{'plant steps/s':>15}{'ms / 60 s rollout':>20}{'x NumPy':>10}")
    rows = [
        (f"NumPy per-step loop ({npy['steps']} steps)", npy["steps_per_s"]),
        ("JAX single, jit", single["steps_per_s"]),
        (f"JAX batched, vmap, 1 device, B={args.batch}", batched_vmap["steps_per_s"]),
        (f"JAX batched, vmap, {n_dev} devices", batched["steps_per_s"]),
        ("  same, sensor chain on", batched_sensors["steps_per_s"]),
        ("  same, sensor chain without the attitude filter", batched_raw_attitude["steps_per_s"]),
    ]
    for name, sps in rows:
        print(f"{name:<34}{sps:>15.4g}{1e3 * steps60 / sps:>20.4g}{sps / npy['steps_per_s']:>10.1f}")
    print()
    print(f"NumPy {npy['steps']}-step run: median {npy['median_s'] * 1e3:.1f} ms over {args.repeats}")
    print(f"JAX single 60 s rollout: median {single['median_s'] * 1e3:.2f} ms over {args.repeats}, "
          f"compile (lower+compile) {single['compile_s']:.2f} s")
    print(f"JAX batched: median {batched['median_s']:.2f} s per call over {args.batch_repeats} "
          f"(runs {', '.join(f'{t:.2f}' for t in batched['times'])} s), compile {batched['compile_s']:.2f} s, "
          f"{batched['median_s'] / args.batch * 1e3:.3f} ms per rollout, "
          f"batched/single throughput {batched['steps_per_s'] / single['steps_per_s']:.2f}x, "
          f"spread of final eta across the batch {batched['final_eta_spread']:.3g}, "
          f"CPU cores busy during the batched calls {batched['cores_used']:.2f} of {os.cpu_count()}")
    print(f"sensor chain added time, {args.overhead_rounds} alternating rounds: median "
          f"{overhead['sensors']['median_pct']:.1f} % (rounds {', '.join(f'{x:.0f}' for x in overhead['sensors']['pct'])}),"
          f" without the attitude filter {overhead['raw_attitude']['median_pct']:.1f} %")
    if options:
        print(f"batched compile options {options}: {result['batch_compiler_options_speedup']:.2f}x the speed of "
              f"XLA's defaults (median of {args.overhead_rounds} alternating rounds: "
              f"{', '.join(f'{x:.2f}' for x in result['batch_compiler_options_speedup_rounds'])})")
    for name, r in ctrl.items():
        print(f"controller_step via {name:<18} median {r['median_us']:7.1f} us   p99 {r['p99_us']:7.1f} us "
              f"({args.controller_calls} calls)")
    print(f"total benchmark time {total_s:.1f} s; 1-min load average {load_start[0]:.2f} at start, "
          f"{load_end[0]:.2f} at end (other processes share these cores: timings are noisy when it is > 0)")
    print()
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
