"""Robustness studies: the uncertainty file, designs, statistics, per-sample pytrees, chunked runs and engines.

One compiled study (perfect sensing, 2 s horizon) serves the run, resume,
engine and worst-case tests; the rest needs no compile.
"""

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats as sps

import jaxauv
from jaxauv import cli
from jaxauv.io import ConfigError, _scenario_and_seed
from jaxauv.robustness import sampling
from jaxauv.robustness.perturb import Base, layout, ou_current, perturb, to_si
from jaxauv.robustness.spread import NORMAL_CUT, spread_from_doc, scenario_nominal
from jaxauv.robustness.stats import clopper_pearson, sobol_indices, spearman
from jaxauv.robustness.study import (ENVELOPE_BINS, envelope_percentiles, pump_activity_pct, read_chunk, chunk_path,
                                     run_study, spec_from_files, get_study)

SCENARIO = """
[vehicle]
coefficients = "paper"
[environment]
current_mps = [-0.05, 0.0, 0.0]
pipe_diameter_m = 0.8
[sensors]
enabled = false
[simulation]
duration_s = 2.0
dt_s = 0.01
control_period_s = 0.1
[setpoint]
sway_m = 0.1
heave_m = -0.1
pitch_deg = 10.0
yaw_deg = 5.0
"""
SPREAD = """
[design]
method = "sobol"
seed = 7
[vehicle.Y_vv]
distribution = "uniform"
low = 20.57
high = 55.7
[vehicle.mass_kg]
distribution = "normal"
percent = 4
[environment.current_mps]
distribution = "normal"
mean = [-0.05, 0.0, 0.0]
std = [0.01, 0.005, 0.005]
[environment.turbulence_intensity_mps]
distribution = "uniform"
low = 0.0
high = 0.01
[pumps.gain]
distribution = "uniform"
low = 0.8
high = 1.0
[pumps.stuck_off]
distribution = "bernoulli"
probability = 0.1
[initial.pitch_deg]
distribution = "uniform"
low = -1.0
high = 1.0
"""


def _toml(text):
    import tomllib
    return tomllib.loads(text)


def _spread(text, scenario=SCENARIO):
    return spread_from_doc("u.toml", _toml(text), scenario_nominal(_toml(scenario)))


# ---------------------------------------------------------------- the file

BAD = [
    ("[vehicle.Y_vv]\ndistribution = 'uniform'\nlow = 2.0\nhigh = 1.0\n", "[vehicle.Y_vv] high: must be > low"),
    ("[vehicle.Y_vw]\ndistribution = 'uniform'\nlow = 1.0\nhigh = 2.0\n", "[vehicle.Y_vw]: unknown uncertain quantity"),
    ("[vehicle.coefficients]\ndistribution = 'choice'\nvalues = [1]\n", "not one this tool can perturb"),
    ("[hull.mass_kg]\ndistribution = 'uniform'\nlow = 1.0\nhigh = 2.0\n", "[hull]: unknown section"),
    ("[vehicle.mass_kg]\ndistribution = 'gamma'\n", "[vehicle.mass_kg] distribution: expected one of"),
    ("[vehicle.mass_kg]\ndistribution = 'normal'\nmean = 2.5\n", "[vehicle.mass_kg] std: normal needs mean and std"),
    ("[vehicle.mass_kg]\ndistribution = 'normal'\nmean = 2.5\nstd = 1.0\n", "[vehicle.mass_kg]: every value must be > 0"),
    ("[vehicle.mass_kg]\ndistribution = 'uniform'\nlow = 1.0\nhigh = 2.0\nstd = 1.0\n",
     "[vehicle.mass_kg] std: unknown parameter for uniform"),
    ("[environment.current_mps]\ndistribution = 'uniform'\nlow = [0, 0]\nhigh = 1.0\n",
     "[environment.current_mps] low: expected a number or shape [3]"),
    ("[pumps.gain]\ndistribution = 'uniform'\npercent = 10\n", "[pumps.gain] percent: this quantity has no scenario"),
    ("[pumps.gain]\ndistribution = 'bernoulli'\nprobability = 0.1\n", "[pumps.gain] distribution: bernoulli is only"),
    ("[pumps.stuck_off]\ndistribution = 'bernoulli'\nprobability = 1.5\n", "[pumps.stuck_off] probability: must be in"),
    ("[sensors.sonar_dropout]\ndistribution = 'uniform'\nlow = 0.5\nhigh = 1.5\n", "every value must be in [0, 1]"),
    ("[vehicle.bg_m]\ndistribution = 'log_uniform'\nlow = 0.0\nhigh = 1.0\n", "log_uniform needs low > 0"),
    ("[design]\nmethod = 'halton'\n[vehicle.bg_m]\ndistribution = 'uniform'\nlow = 0.0\nhigh = 0.01\n",
     "[design] method: expected one of"),
    ("[failure]\nclearance = 1\n", "[failure] clearance: unknown key"),
    ("[failure]\nsettling_band_pct = 0\n[vehicle.bg_m]\ndistribution = 'uniform'\nlow = 0.0\nhigh = 0.01\n",
     "[failure] settling_band_pct: must be in (0, 100)"),
    ("[design]\nseed = 1\n", "no uncertain quantity"),
]


@pytest.mark.parametrize("text,fragment", BAD)
def test_bad_spread_files_name_file_and_key(text, fragment):
    with pytest.raises(ConfigError) as exc:
        _spread(text)
    msg = str(exc.value)
    assert msg.startswith("u.toml: ") and fragment in msg and "\n" not in msg


def test_cli_bad_spread_exits_2_with_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))  # the command sets the host device count
    s, u = tmp_path / "s.toml", tmp_path / "u.toml"
    s.write_text(SCENARIO)
    u.write_text("[vehicle.Y_vv]\ndistribution = 'uniform'\nlow = 2.0\n")
    out = tmp_path / "out"
    code = cli.main(["robustness", "--scenario", str(s), "--spread", str(u), "--samples", "4", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and f"{u}: [vehicle.Y_vv] high: uniform needs high and low" in err[0]
    assert not out.exists()  # nothing half-written
    u.write_text("[sensors.sonar_noise_m]\ndistribution = 'uniform'\nlow = 0.001\nhigh = 0.002\n")
    code = cli.main(["robustness", "--scenario", str(s), "--spread", str(u), "--samples", "4", "--out", str(out)])
    assert code == 2 and "[sensors] enabled = false" in capsys.readouterr().err and not out.exists()
    code = cli.main(["robustness", "--scenario", str(s), "--spread", str(u), "--samples", "4", "--out", str(out),
                     "--host-devices", "0"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and err == ["jaxauv: error: --host-devices: expected an integer >= 1, got 0"] and not out.exists()


def test_transforms_are_the_inverse_cdfs():
    sp = _spread(SPREAD + "[sensors.sonar_noise_m]\ndistribution = 'log_uniform'\nlow = 0.001\nhigh = 0.1\n"
                 "[vehicle.bg_m]\ndistribution = 'choice'\nvalues = [0.001, 0.002, 0.004]\n",
                 SCENARIO.replace("enabled = false", "enabled = true"))
    u = np.array([[0.0] * sp.design_dims, [0.25] * sp.design_dims, [0.999] * sp.design_dims])
    v = sp.transform(u)
    cols = sp.columns()
    c = lambda name: v[:, cols.index(name)]  # noqa: E731
    np.testing.assert_allclose(c("vehicle.Y_vv"), 20.57 + u[:, 0] * (55.7 - 20.57))
    cut = sps.norm.cdf(NORMAL_CUT)
    z = sps.norm.ppf((1 - cut) + u[:, 0] * (2 * cut - 1))
    np.testing.assert_allclose(c("vehicle.mass_kg"), 2.5 + 0.1 * z)  # 4 % of the scenario's 2.5 kg
    np.testing.assert_allclose(c("environment.current_mps[1]"), 0.005 * z, atol=1e-15)
    np.testing.assert_allclose(c("sensors.sonar_noise_m"), 0.001 * 100.0 ** u[:, 0])
    np.testing.assert_array_equal(c("vehicle.bg_m"), [0.001, 0.001, 0.004])
    np.testing.assert_array_equal(c("pumps.stuck_off[3]"), [1.0, 0.0, 0.0])  # u < 0.1
    assert sp.design_dims == sp.dims - 0 and len(cols) == 1 + 1 + 3 + 3 + 7 + 7 + 1 + 1 + 1


# ---------------------------------------------------------------- designs

@pytest.mark.parametrize("method", ["sobol", "lhs", "random"])
def test_design_rows_do_not_depend_on_chunking(method):
    sp = dataclasses.replace(_spread(SPREAD), method=method)
    whole = sampling.design(sp, 50, 0, 50)
    parts = [sampling.design(sp, 50, a, min(a + 7, 50)) for a in range(0, 50, 7)]
    for k in range(4):
        np.testing.assert_array_equal(whole[k], np.concatenate([p[k] for p in parts]))
    u = whole[0]
    assert u.shape == (50, sp.design_dims) and np.all((u >= 0) & (u < 1))
    if method == "lhs":  # one point per stratum in every column
        np.testing.assert_array_equal(np.sort(np.floor(u * 50), axis=0), np.tile(np.arange(50)[:, None], (1, u.shape[1])))


def test_saltelli_design_rows():
    sp = dataclasses.replace(_spread(SPREAD), sobol_indices=True)
    d = sp.design_dims
    u, role, base, noise = sampling.design(sp, 3, 0, 3 * (d + 2))
    a, b = u[role == 0], u[role == 1]
    assert sampling.total_runs(sp, 3) == 3 * (d + 2) and len(a) == len(b) == 3
    for j in range(3):
        for k in range(d):
            row = u[j * (d + 2) + 2 + k]
            expect = a[j].copy()
            expect[k] = b[j, k]
            np.testing.assert_array_equal(row, expect)
    np.testing.assert_array_equal(noise[role == 1], 2 * np.arange(3) + 1)
    np.testing.assert_array_equal(noise[role != 1], np.repeat(2 * np.arange(3), d + 1))


# ---------------------------------------------------------------- statistics

def test_clopper_pearson_exact():
    lo, hi = clopper_pearson(0, 100)
    assert lo == 0.0 and hi == pytest.approx(1 - 0.025 ** (1 / 100), rel=1e-12)
    lo, hi = clopper_pearson(100, 100)
    assert hi == 1.0 and lo == pytest.approx(0.025 ** (1 / 100), rel=1e-12)
    lo, hi = clopper_pearson(5, 100)
    # the defining property: the binomial tails at the bounds are alpha/2
    assert sps.binom.sf(4, 100, lo) == pytest.approx(0.025, rel=1e-9)
    assert sps.binom.cdf(5, 100, hi) == pytest.approx(0.025, rel=1e-9)


def test_spearman_matches_scipy_and_sobol_indices_match_a_linear_model():
    rng = np.random.default_rng(0)
    x = rng.random((300, 3))
    y = x[:, 0] ** 3 - 0.3 * x[:, 1] + 0.05 * rng.random(300)
    y[5] = np.nan
    ok = np.isfinite(y)
    np.testing.assert_allclose(spearman(x, y), [sps.spearmanr(x[ok, i], y[ok])[0] for i in range(3)], rtol=1e-12)
    sp = dataclasses.replace(_spread("[vehicle.bg_m]\ndistribution='uniform'\nlow=0.0\nhigh=1.0\n"
                                     "[vehicle.mass_kg]\ndistribution='uniform'\nlow=1.0\nhigh=2.0\n"
                                     "[vehicle.rho_kgpm3]\ndistribution='uniform'\nlow=990.0\nhigh=1010.0\n"),
                             sobol_indices=True)
    n = 2048
    u, *_ = sampling.design(sp, n, 0, sampling.total_runs(sp, n))
    a = np.array([1.0, 2.0, 3.0])
    s1, st = sobol_indices(u @ a, 3)  # additive: S1 = ST = a^2 / sum a^2 for independent uniforms
    np.testing.assert_allclose(s1, a**2 / np.sum(a**2), atol=0.01)
    np.testing.assert_allclose(st, a**2 / np.sum(a**2), atol=0.01)


def test_envelope_percentiles_from_histograms():
    rng = np.random.default_rng(1)
    y = rng.normal(0.0, 0.1, size=(5000, 3))
    lo, hi, nb = -0.5, 0.5, ENVELOPE_BINS
    b = np.clip(np.floor((y - lo) / ((hi - lo) / nb)).astype(int) + 1, 0, nb + 1)
    hist = np.stack([np.bincount(b[:, t], minlength=nb + 2) for t in range(3)])
    p = envelope_percentiles(hist, lo, hi, qs=(1, 50, 99))
    exact = np.percentile(y, [1, 50, 99], axis=0)
    assert np.max(np.abs(p - exact)) <= (hi - lo) / nb  # to a bin width


def test_pump_activity_pct_of_a_chattering_pump():
    q = np.zeros((400, 7))
    q[:, 2] = 1e-5 * (np.arange(400) % 2)  # +-1e-5 m^3/s every period: |change| = 1e-5 each step
    q[:199, 4] = 3e-5  # a change before the window (its 200 changes span t = 19.9..39.9 s) does not count
    act = np.asarray(pump_activity_pct(jnp.asarray(q), 3e-5, 0.1))
    np.testing.assert_allclose(act, [0, 0, 100.0 / 3, 0, 0, 0, 0], rtol=1e-6, atol=1e-9)


# ---------------------------------------------------------------- per-sample pytrees

def test_perturb_matches_the_scenario_loader():
    """A sample's vehicle is the one the loader builds with the key changed (controller design kept nominal)."""
    scen = SCENARIO.replace("enabled = false", "enabled = true")
    text = ("[vehicle.Y_vv]\ndistribution='uniform'\nlow=20\nhigh=50\n[vehicle.mass_kg]\ndistribution='uniform'\n"
            "low=2\nhigh=3\n[vehicle.bg_m]\ndistribution='uniform'\nlow=0.001\nhigh=0.01\n"
            "[sensors.sonar_dropout]\ndistribution='uniform'\nlow=0\nhigh=0.2\n"
            "[sensors.mount_offsets_m]\ndistribution='uniform'\nlow=-0.01\nhigh=0.01\n"
            "[sensors.angle_errors_deg]\ndistribution='uniform'\nlow=-2\nhigh=2\n"
            "[initial.yaw_deg]\ndistribution='uniform'\nlow=-3\nhigh=3\n")
    sp = _spread(text, scen)
    vehicle, scenario, seed = _scenario_and_seed("s.toml", _toml(scen))
    base = Base(vehicle, scenario, jaxauv.recommended_gains(), True, seed)
    vals = np.array([[33.0, 2.7, 0.004, 0.15, *np.linspace(-0.009, 0.009, 9), 1.0, -1.5, 0.5, 2.0]])
    v, s = perturb(base, layout(sp), jnp.asarray(to_si(sp, vals)[0], jnp.float32), jax.random.key(0))
    offsets = np.linspace(-0.009, 0.009, 9).reshape(3, 3).tolist()
    doc = _toml(scen)
    doc["vehicle"].update(Y_vv=33.0, mass_kg=2.7, bg_m=0.004)
    doc["sensors"].update(sonar_dropout=0.15, mount_offsets_m=offsets, angle_errors_deg=[1.0, -1.5, 0.5])
    doc["initial"] = {"yaw_deg": 2.0}
    v2, s2, _ = _scenario_and_seed("s.toml", doc)
    for a, b in zip(jax.tree.leaves(v), jax.tree.leaves(v2)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-7, atol=1e-12)
    for a, b in zip(jax.tree.leaves(s), jax.tree.leaves(s2)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-7, atol=1e-9)
    assert float(v.hydro.Y_vv) == pytest.approx(-33.0)  # the file's magnitude, the SNAME sign


def test_ou_current_statistics():
    sigma, tau, ts = 0.02, 2.0, 0.1
    c = np.asarray(ou_current(jnp.asarray([-0.05, 0.0, 0.0]), jnp.asarray(sigma), jnp.asarray(tau), jnp.asarray(ts),
                              40000, jax.random.key(3)))
    w = c - np.array([-0.05, 0.0, 0.0])
    a = np.exp(-ts / tau)
    assert np.std(w, axis=0) == pytest.approx([sigma] * 3, rel=0.06)
    lag1 = [np.corrcoef(w[:-1, i], w[1:, i])[0, 1] for i in range(3)]
    np.testing.assert_allclose(lag1, a, atol=0.01)


# ---------------------------------------------------------------- compiled study

@pytest.fixture(scope="module")
def study_files(tmp_path_factory):
    # the Dask workers load the study's executable from the run's compilation cache (tests/conftest.py)
    d = tmp_path_factory.mktemp("robust")
    (d / "s.toml").write_text(SCENARIO)
    (d / "u.toml").write_text(SPREAD)
    spec = spec_from_files(str(d / "s.toml"), str(d / "u.toml"), jaxauv.recommended_gains(), 10, 4)
    return d, spec


@pytest.fixture(scope="module")
def uninterrupted(study_files):
    d, spec = study_files
    study, merged = run_study(spec, str(d / "full"), progress=False)
    return study, merged


def test_study_runs_and_neutral_hooks_change_nothing(uninterrupted):
    study, merged = uninterrupted
    assert merged.have.all() and merged.metrics.shape == (10, len(study.metric_names))
    assert np.all(merged.column("nonfinite") == 0)
    # the nominal sample (pump gains 1, no turbulence: a (ticks, 3) current of the mean) = the plain rollout
    one = jax.tree.map(lambda x: x[None], study.base.scenario)
    traj = jaxauv.simulate_batch(study.base.vehicle, study.base.gains, one, in_axes=(None, None, 0))
    metrics, _ = study.evaluate(study.nominal[None], np.array([0]))
    plain, _ = jax.jit(study._metrics)(jax.tree.map(lambda x: x[0], traj), study.base.scenario)
    np.testing.assert_allclose(metrics[0], np.asarray(plain), rtol=1e-5, atol=1e-7)


def test_stuck_pumps_deliver_nothing(uninterrupted):
    study, _ = uninterrupted
    cols = study.spread.columns()
    v = study.nominal.copy()
    v[[cols.index(f"pumps.stuck_off[{i}]") for i in range(7)]] = 1.0
    v[[cols.index(f"environment.current_mps[{i}]") for i in range(3)]] = 0.0
    m, sig = study.evaluate(v[None], np.array([0]))
    names = study.metric_names
    assert m[0, names.index("pump_activity_pct")] == 0.0
    # no thrust, no current, neutral buoyancy and a level start: the vehicle does not move
    assert m[0, names.index("y_at_min_clearance_m")] == 0.0 and m[0, names.index("z_at_min_clearance_m")] == 0.0
    assert np.all(sig[0, :, 1:3] == 0.0)


def test_resume_equals_uninterrupted_and_outputs(uninterrupted, study_files, capsys):
    from jaxauv.robustness import report

    study, full = uninterrupted
    d, spec = study_files
    out = str(d / "part")
    run_study(spec, out, progress=False)
    os.remove(chunk_path(out, 1))
    with open(chunk_path(out, 2), "r+b") as fh:  # a chunk file cut short, as by a kill during a copy
        fh.truncate(50)
    assert read_chunk(out, 2) is None
    with pytest.raises(ConfigError, match="use --resume"):
        run_study(spec, out, progress=False)
    _, resumed = run_study(spec, out, resume=True, progress=False)
    assert resumed.computed_runs == 4 + 2  # chunk 1 (4 runs) and chunk 2 (the last, 2 runs)
    np.testing.assert_array_equal(resumed.metrics, full.metrics)
    np.testing.assert_array_equal(resumed.histogram, full.histogram)
    other = dataclasses.replace(spec, n_base=11)
    with pytest.raises(ConfigError, match="spec_hash"):
        run_study(other, out, resume=True, progress=False)
    summary = report.summarise(study, resumed, engine="test")
    pytest.importorskip("pyarrow", reason="samples.parquet needs pyarrow (pip install 'jaxauv[robustness]')")
    paths = report.write_outputs(out, study, resumed, summary)
    import pyarrow.parquet as pq
    t = pq.read_table(os.path.join(out, "samples.parquet"))
    assert t.num_rows == 10 and "in.vehicle.Y_vv" in t.column_names and "status" in t.column_names
    np.testing.assert_array_equal(t.column("min_wall_clearance_m").to_numpy(), full.column("min_wall_clearance_m"))
    s = json.load(open(os.path.join(out, "summary.json")))
    k = s["failure"]["wall_contact"]["count"]
    assert s["failure"]["wall_contact"]["ci95"][1] == pytest.approx(clopper_pearson(k, 10)[1])
    assert s["percentiles"]["min_wall_clearance_m"]["p50"] == pytest.approx(
        float(np.percentile(full.column("min_wall_clearance_m"), 50)))
    assert all(os.path.getsize(p) > 0 for p in paths) and len(paths) == 7


def test_worst_runs_rank_by_wall_severity_and_the_table_prints_null_figures(uninterrupted):
    from jaxauv.robustness import report
    from jaxauv.robustness.worst import severity

    study, merged = uninterrupted
    k = float(study.base.scenario.pipe.wall.stiffness)
    sev = severity(study, merged.metrics)
    np.testing.assert_allclose(sev, merged.column("peak_contact_force_n") / k - merged.column("min_wall_clearance_m"))
    ranked = report.worst_indices(study, merged, 10)
    assert ranked == [int(i) for i in np.argsort(-sev, kind="stable")]
    summary = report.summarise(study, merged, engine="test")
    summary["worst"][0]["metrics"]["min_wall_clearance_m"] = None  # a non-finite run's figure, as summary.json has it
    table = report.format_table(summary)
    assert f"run {ranked[0]}: peak contact force" in table and "clearance n/a m" in table

def test_dask_local_cluster_survives_a_killed_worker_with_the_same_bits(uninterrupted, study_files):
    pytest.importorskip("distributed", reason="needs dask[distributed] (pip install 'jaxauv[dask]')")
    import signal

    import dask
    from distributed.diagnostics.plugin import SchedulerPlugin

    from jaxauv.robustness.engines import Dask

    _, ref = uninterrupted
    d, spec = study_files
    killed = {}

    class Dispatches(SchedulerPlugin):
        """Which worker each chunk task is sent to, and which worker finished it."""

        def __init__(self, scheduler):
            self.scheduler, self.sent, self.done = scheduler, [], []

        def transition(self, key, start, finish, *args, stimulus_id=None, **kwargs):
            if not str(key).startswith("jaxauv-chunk-"):
                return
            if finish == "processing":
                self.sent.append((key, self.scheduler.tasks[key].processing_on.address))
            elif start == "processing" and finish == "memory":
                self.done.append((key, kwargs.get("worker")))

    class KillAfterFirst:
        """The Dask engine, killing (SIGKILL) a worker that is running a chunk once the first chunk is back."""

        def __init__(self, inner):
            self.inner, self.name = inner, inner.name

        def run(self, spec, chunks):
            for i, r in enumerate(self.inner.run(spec, chunks)):
                if i == 0:
                    sched = self.inner.cluster.scheduler
                    busy = [a for a, ws in sched.workers.items() if ws.processing]
                    addr = busy[-1]
                    killed["addr"] = addr
                    os.kill(pids[addr], signal.SIGKILL)
                yield r

    # no work stealing: a chunk moves to another worker only when its worker dies
    with dask.config.set({"distributed.scheduler.work-stealing": False}):
        with Dask("local:2") as engine:
            sched = engine.cluster.scheduler
            rec = Dispatches(sched)
            sched.add_plugin(rec, name="jaxauv-test-dispatches")
            pids = engine.client.run(os.getpid)
            _, merged = run_study(spec, str(d / "kill"), engine=KillAfterFirst(engine), progress=False)
    # the study completed and equals the in-process run to the bit (same chunk shape, another engine)
    assert merged.have.all()
    np.testing.assert_array_equal(merged.metrics, ref.metrics)
    np.testing.assert_array_equal(merged.histogram, ref.histogram)
    # only the chunks the killed worker held unfinished were sent again, each once more
    addr = killed["addr"]
    held = {k for k, a in rec.sent if a == addr} - {k for k, a in rec.done if a == addr}
    counts = {}
    for k, _ in rec.sent:
        counts[k] = counts.get(k, 0) + 1
    again = {k for k, n in counts.items() if n > 1}
    assert len(held) >= 1 and again == held and all(counts[k] == 2 for k in again)
    assert len(rec.sent) == 3 + len(held) and len({k for k, _ in rec.done}) == 3


def test_gradient_worst_case_climbs_and_is_verified_on_the_hard_logic(uninterrupted):
    from jaxauv.robustness.worst import gradient_worst_case

    study, merged = uninterrupted
    wc = gradient_worst_case(study, merged, pool=4, starts=2, steps=3, learning_rate=0.1)
    g = wc["gradient"]
    hist = np.array(g["smooth_margin_history_m"])  # (steps, starts)
    assert hist.shape == (3, 2) and np.all(np.isfinite(hist))
    assert np.max(hist[-1]) > np.max(hist[0])  # the ascent raises the smooth margin
    assert g["rollouts"] == 4 + 2 * 3 + 4 and g["wall_severity_m"] == pytest.approx(
        max(g["hard_severity_of_candidates_m"]))
    # the reported figure is a hard-logic run: re-running its inputs gives it again, severity = F_peak / k - clearance
    cols = study.spread.columns()
    vals = np.array([[g["inputs"][c] for c in cols]])
    m, _ = study.evaluate(vals, np.array([g["noise_index"]]))
    names = study.metric_names
    k = float(study.base.scenario.pipe.wall.stiffness)
    assert m[0, names.index("min_wall_clearance_m")] == pytest.approx(g["min_wall_clearance_m"], abs=1e-6)
    assert m[0, names.index("peak_contact_force_n")] == pytest.approx(g["peak_contact_force_n"], abs=1e-4)
    assert g["wall_severity_m"] == pytest.approx(g["peak_contact_force_n"] / k - g["min_wall_clearance_m"], abs=1e-9)
    # the Monte Carlo worst is the most severe run of the study
    from jaxauv.robustness.worst import severity
    assert wc["monte_carlo"]["wall_severity_m"] == pytest.approx(np.nanmax(severity(study, merged.metrics)))
    # the verdict against the target (at least as severe with a tenth of the runs), and what it says when missed
    c = wc["comparison"]
    mc = wc["monte_carlo"]["wall_severity_m"]
    assert c["met"] == (g["wall_severity_m"] >= mc and 10 * g["rollouts"] <= wc["monte_carlo"]["runs_total"])
    assert c["rollout_ratio"] == pytest.approx(g["rollouts"] / wc["monte_carlo"]["runs_total"])
    # a ratio of severities only means something for a strike (severity > 0: here no run touches the wall)
    assert c["severity_ratio"] == (pytest.approx(g["wall_severity_m"] / mc) if mc > 0 else None)
    sev = severity(study, merged.metrics)[np.flatnonzero(merged.have)]
    assert c["monte_carlo_worst_at_equal_rollouts_m"] == pytest.approx(np.nanmax(sev[:g["rollouts"]]))
    from jaxauv.robustness.report import _verdict
    line = _verdict(c)
    assert line.startswith("target met" if c["met"] else "target missed")
    if not c["met"]:
        far = c["farthest_apart"]
        assert len(far) == 3 and far[0]["fraction_of_range"] >= far[-1]["fraction_of_range"]
        assert far[0]["input"] in line
    sp = study.spread
    for q, s in sp.slices():  # the projection keeps the search inside the box
        b = q.bounds()
        if b is not None:
            assert np.all(vals[0, s] >= b[0] - 1e-6) and np.all(vals[0, s] <= b[1] + 1e-6)
