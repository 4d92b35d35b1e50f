"""A lockstep HIL run over a real pty equals ``simulate`` of the same scenario (tethered and onboard)."""

import jax
import numpy as np
import pytest

pytest.importorskip("serial", reason="pyserial is not installed")

import hil_support as H  # noqa: E402
from jaxauv import io, simulate  # noqa: E402
from jaxauv.hil.host import HostLoop  # noqa: E402
from jaxauv.hil.link import Link, open_port  # noqa: E402

POS_TOL_M, ANG_TOL_DEG = 1e-5, 1e-4


@pytest.fixture(scope="module")
def scenario(tmp_path_factory):
    return H.write_scenario(tmp_path_factory.mktemp("hil-lockstep"))


@pytest.fixture(scope="module")
def due(scenario, tmp_path_factory):
    # compiled-in gains other than the host's: an onboard run flies the host's only if the upload worked
    with H.running_due(scenario, tmp_path_factory.getbasetemp(), "--lockstep", "--gains", "paper") as proc:
        yield proc


@pytest.fixture(scope="module")
def reference(scenario, due):
    world = H.world(scenario)
    vehicle, scen, seed = io.load_scenario_with_seed(scenario)
    traj = simulate(vehicle, world.gains, scen, key=jax.random.key(seed))
    return world, traj


def _run(due, world, mode, tmp_path, **options):
    due.drain()
    start = len(due.log)
    link = Link(open_port(due.port))
    try:
        loop = HostLoop(world, link, mode=mode, lockstep=True, out_dir=str(tmp_path), port_name=due.port, **options)
        code = loop.run()
    finally:
        link.close()
    due.event("disconnected", 10)
    assert code == 0, (loop.transitions, due.log[start:][-12:])
    ticks = [o for o in due.log[start:] if "tick" in o]
    eta = np.array([o["eta"] for o in ticks if o["tick"] < H.SCENARIO_TICKS])
    assert [o["tick"] for o in ticks[:H.SCENARIO_TICKS]] == list(range(H.SCENARIO_TICKS))
    return loop, eta


def _compare(eta, traj, label):
    ref = np.asarray(traj.eta, np.float64)
    pos = float(np.max(np.abs(eta[:, :3] - ref[:, :3])))
    ang = float(np.degrees(np.max(np.abs(eta[:, 3:] - ref[:, 3:]))))
    moved = float(np.max(np.abs(ref[-1, 3:] - ref[0, 3:])))
    print(f"\nlockstep {label} vs simulate over {len(eta)} periods: {pos:.3g} m, {ang:.3g} deg")
    assert np.degrees(moved) > 1.0  # the run did something: the comparison is not of two vehicles at rest
    assert pos <= POS_TOL_M and ang <= ANG_TOL_DEG


def test_lockstep_tethered_equals_simulate(due, reference, tmp_path):
    world, traj = reference
    loop, eta = _run(due, world, "tethered", tmp_path)
    _compare(eta, traj, "tethered")
    # what the host's estimator saw is what the simulation's controller saw
    log = io.read_trajectory_csv(tmp_path / "trajectory.csv")
    meas = np.asarray(traj.measurement, np.float64)
    assert np.allclose(log["y_m"], meas[:, 1], atol=1e-8) and np.allclose(log["z_m"], meas[:, 2], atol=1e-8)
    assert np.allclose(log["pitch_deg"], np.degrees(meas[:, 3]), atol=1e-6)
    flows = np.stack([log[f"Qcmd{i}_lps"] for i in range(1, 8)], 1)
    assert np.allclose(flows, np.asarray(traj.flows, np.float64) * 1e3, atol=1e-7)
    assert loop.stats()["frames"]["rejected"] == 0


def test_lockstep_onboard_equals_simulate(due, reference, tmp_path):
    """The emulated firmware's own estimator and controller (the same functions), with the gains the host
    uploaded (its compiled-in ones are Table VI's), fly the same run."""
    world, traj = reference
    loop, eta = _run(due, world, "onboard", tmp_path, send_gains=True)  # GAINS_SET, then ARM
    _compare(eta, traj, "onboard")
    # the firmware's estimate (float32 on the wire) is the simulation's measurement
    log = io.read_trajectory_csv(tmp_path / "trajectory.csv")
    meas = np.asarray(traj.measurement, np.float64)
    assert np.allclose(log["y_m"], meas[:, 1], atol=1e-8) and np.allclose(log["z_m"], meas[:, 2], atol=1e-8)
    flows = np.stack([log[f"Qcmd{i}_lps"] for i in range(1, 8)], 1)
    assert np.allclose(flows, np.asarray(traj.flows, np.float64) * 1e3, atol=1e-6)


def test_seed_changes_the_run(reference, tmp_path):
    """Guard for the comparisons above: another sensor seed changes the measurements by far more than
    the tolerance the tests allow them (over 3 s it hardly moves the vehicle, hence both checks)."""
    world, traj = reference
    vehicle, scen, seed = io.load_scenario_with_seed(H.write_scenario(tmp_path))
    other = simulate(vehicle, world.gains, scen, key=jax.random.key(seed + 1))
    assert np.max(np.abs(np.asarray(other.measurement) - np.asarray(traj.measurement))[:, 1:3]) > 1e-4



@pytest.fixture(scope="module")
def rate_reference(scenario):
    """The short scenario with the derivative from the measured rate on all four axes, flown with Table VI's
    gains (the recommended ones saturate every pump in these 3 s, where the derivative path cannot show),
    its simulation, and the simulation of the same gains without the option."""
    from jaxauv.hil.models import World

    with open(scenario) as fh:
        text = fh.read()
    path = scenario.replace("short.toml", "short_rate.toml")
    with open(path, "w") as fh:
        fh.write(text.replace('logic = "hard"', 'logic = "hard"\nderivative_from_rate = true'))
    vehicle, scen, seed = io.load_scenario_with_seed(path)
    world = World(vehicle, io.paper_gains(), scen, seed)
    world.warm_up()
    assert world.controller.derivative_from_rate == (False, True, True, True, True)
    plain = io.load_scenario_with_seed(scenario)[1]
    return world, (simulate(vehicle, world.gains, scen, key=jax.random.key(seed)),
                   simulate(vehicle, world.gains, plain, key=jax.random.key(seed)))


@pytest.mark.parametrize("mode", ["tethered", "onboard"])
def test_lockstep_with_rates_equals_simulate(due, rate_reference, mode, tmp_path):
    """The derivative from the measured rate through the hardware path: tethered, the host's controller takes
    the estimator's rates; onboard, the emulated firmware (booted without the option) gets the rate axes in
    GAINS_SET; either way the run is simulate's, and the option moved the vehicle by far more than the
    tolerance (so the comparison would see it missing)."""
    world, (traj, plain) = rate_reference
    loop, eta = _run(due, world, mode, tmp_path, **({"send_gains": True} if mode == "onboard" else {}))
    ref = np.asarray(traj.eta, np.float64)
    pos = float(np.max(np.abs(eta[:, :3] - ref[:, :3])))
    ang = float(np.degrees(np.max(np.abs(eta[:, 3:] - ref[:, 3:]))))
    off = np.abs(np.asarray(plain.eta, np.float64) - ref)
    print(f"\nlockstep {mode} with rates vs simulate: {pos:.3g} m, {ang:.3g} deg; the option moved it "
          f"{off[:, :3].max():.3g} m, {np.degrees(off[:, 3:].max()):.3g} deg")
    assert pos <= POS_TOL_M and ang <= ANG_TOL_DEG
    assert off[:, :3].max() > 10 * POS_TOL_M and np.degrees(off[:, 3:].max()) > 10 * ANG_TOL_DEG
