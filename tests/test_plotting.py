"""Figures a person can read: assertions on the matplotlib objects, not on the PNG bytes."""

import json
import types

import numpy as np
import pytest

from jaxauv import plotting

matplotlib = pytest.importorskip("matplotlib")
from matplotlib.ticker import MaxNLocator  # noqa: E402

N = 600  # a 60 s run at 0.1 s
T = np.arange(N) * 0.1


@pytest.fixture(scope="module")
def traj():
    """A trajectory-shaped record: pitch stepped by 10 deg, sway +0.1 m, the other axes flat (1e-9 noise)."""
    rng = np.random.default_rng(0)
    eta = 1e-9 * rng.normal(size=(N, 6))
    nu = 1e-9 * rng.normal(size=(N, 6))
    rise = 1.0 - np.exp(-T / 3.0)
    eta[:, 4] += np.radians(10.0) * rise
    eta[:, 1] += 0.1 * rise
    setpoint = np.zeros((N, 5))
    setpoint[:, 3] = np.radians(10.0)
    setpoint[:, 1] = 0.1
    commanded = np.clip(3e-5 * rng.uniform(0.2, 1.0, size=(N, 7)), 0.0, 3e-5)
    delivered = np.copy(commanded)
    for k in range(1, N):  # a first-order lag behind the commands
        delivered[k] = delivered[k - 1] + 0.4 * (commanded[k - 1] - delivered[k - 1])
    return types.SimpleNamespace(t=T, eta=eta, nu=nu, setpoint=setpoint, flows=commanded, pump_flows=delivered)


def _panels(fig):
    """The six state panels by name (subplots 3 x 2, filled column by column)."""
    axes = np.array(fig.axes).reshape(3, 2)
    return dict(zip(("surge", "sway", "heave", "pitch", "yaw", "roll"), axes.T.ravel()))


def _horizontal_levels(ax):
    levels = []
    for line in ax.get_lines():
        x, y = np.asarray(line.get_xdata(), np.float64), np.asarray(line.get_ydata(), np.float64)
        if x.shape == (2,) and np.allclose(x, [0, 1]) and y[0] == y[1]:  # axhline: x in axes fractions
            levels.append((float(y[0]), line.get_label()))
    return levels


def test_states_draw_the_pipe_limits_on_sway_and_heave(traj):
    fig = plotting.states_figure(traj, pipe_radius=0.4, hull_radius=0.05, as_png=False)
    try:
        panels = _panels(fig)
        for name in ("sway", "heave"):
            levels = _horizontal_levels(panels[name])
            assert sorted(v for v, _ in levels) == pytest.approx([-0.35, 0.35], abs=1e-12), name
            assert any("pipe wall" in label for _, label in levels), levels
            lo, hi = panels[name].get_ylim()
            assert lo <= -0.35 and hi >= 0.35  # both limits in view
        for name in ("surge", "pitch", "yaw", "roll"):
            assert _horizontal_levels(panels[name]) == [], name
        assert any("pipe wall" in t.get_text() for t in fig.legends[0].get_texts())
    finally:
        matplotlib.pyplot.close(fig)
    # without the radii nothing is drawn (and nothing pretends to be a wall)
    fig = plotting.states_figure(traj, as_png=False)
    try:
        assert all(_horizontal_levels(ax) == [] for ax in fig.axes)
    finally:
        matplotlib.pyplot.close(fig)


def test_states_flat_axes_are_not_blown_up(traj):
    fig = plotting.states_figure(traj, as_png=False)
    try:
        panels = _panels(fig)
        for name, span in plotting.STATES_MIN_SPAN.items():
            lo, hi = panels[name].get_ylim()
            assert hi - lo >= span * (1 - 1e-12), name
        # the 1e-9 noise on the unstepped axes sits in the middle of a span 1e6 times larger
        for name in ("surge", "yaw", "roll"):
            lo, hi = panels[name].get_ylim()
            assert hi - lo == pytest.approx(plotting.STATES_MIN_SPAN[name]) and abs(lo + hi) < 1e-6
        # a stepped axis still scales to its data: pitch 0 -> 10 deg
        lo, hi = panels["pitch"].get_ylim()
        assert lo <= 0.0 and 10.0 <= hi <= 11.5
    finally:
        matplotlib.pyplot.close(fig)


def test_states_legend_covers_no_panel_and_no_label(traj):
    fig = plotting.states_figure(traj, pipe_radius=0.4, hull_radius=0.05, as_png=False)
    try:
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        assert len(fig.legends) == 1 and all(ax.get_legend() is None for ax in fig.axes)
        box = fig.legends[0].get_window_extent(renderer)
        for ax in fig.axes:
            assert not box.overlaps(ax.get_window_extent(renderer))
            assert not box.overlaps(ax.yaxis.label.get_window_extent(renderer))
        assert not box.overlaps(fig._suptitle.get_window_extent(renderer))
    finally:
        matplotlib.pyplot.close(fig)


def test_flows_one_panel_per_jet_with_commanded_and_delivered(traj):
    fig = plotting.flows_figure(traj, as_png=False)
    try:
        assert len(fig.axes) == 7
        tops = set()
        for i, ax in enumerate(fig.axes):
            assert ax.get_title(loc="left").startswith(f"J{i + 1} ")
            lines = {line.get_label(): line for line in ax.get_lines()}
            assert set(lines) == {"commanded", "delivered"}
            np.testing.assert_allclose(lines["commanded"].get_ydata(), 1e3 * traj.flows[:, i])
            np.testing.assert_allclose(lines["delivered"].get_ydata(), 1e3 * traj.pump_flows[:, i])
            lo, hi = ax.get_ylim()
            assert lo == 0.0 and hi >= 1e3 * max(traj.flows[:, i].max(), traj.pump_flows[:, i].max())
            tops.add(hi)
            assert ax.get_xlim() == pytest.approx((0.0, T[-1]))
        assert len(tops) == 1  # one flow scale for every pump
    finally:
        matplotlib.pyplot.close(fig)


@pytest.mark.parametrize("steps", [4, 10, 37])
def test_loss_ticks_are_whole_steps(steps):
    history = [{"step": k, "loss": 2.0 * 0.8**k, "accepted": k != 2} for k in range(steps)]
    fig = plotting.loss_figure(history, as_png=False)
    try:
        ax = fig.axes[0]
        locator = ax.xaxis.get_major_locator()
        assert isinstance(locator, MaxNLocator)
        lo, hi = ax.get_xlim()
        ticks = [x for x in locator() if lo <= x <= hi]
        assert len(ticks) >= 2 and all(float(x).is_integer() for x in ticks), ticks
    finally:
        matplotlib.pyplot.close(fig)


def test_triangulation_has_a_millimetre_error_panel_beside_the_geometry():
    rng = np.random.default_rng(1)
    bias_u = np.array([1.4e-3, 1.8e-3])
    fix_u = bias_u + 2e-3 * rng.normal(size=(500, 2))
    fix_c = 2e-3 * rng.normal(size=(400, 2))
    fig = plotting.triangulation_figure(fix_u, fix_c, 0.2, as_png=False)
    try:
        geo, err_u, err_c = fig.axes
        assert "[m]" in geo.get_xlabel() and geo.get_xlim()[1] >= 0.2 and geo.get_xlim()[0] <= -0.2
        for ax, fix in ((err_u, fix_u), (err_c, fix_c)):
            assert "[mm]" in ax.get_xlabel() and "[mm]" in ax.get_ylabel()
            dots, mean = ax.get_lines()[:2]
            np.testing.assert_allclose(dots.get_xdata(), 1e3 * fix[:, 0])
            np.testing.assert_allclose(dots.get_ydata(), -1e3 * fix[:, 1])  # drawn up = -z
            np.testing.assert_allclose([mean.get_xdata()[0], mean.get_ydata()[0]],
                                       [1e3 * fix[:, 0].mean(), -1e3 * fix[:, 1].mean()])
            lo, hi = ax.get_xlim()
            reach = 1e3 * np.max(np.abs(fix))
            assert hi >= reach and lo <= -reach and hi - lo < 4 * reach  # millimetres fill the panel
        assert err_u.get_xlim() == err_c.get_xlim()  # one scale, so the two records compare
    finally:
        matplotlib.pyplot.close(fig)


def test_cli_simulate_passes_the_pipe_and_hull_radius(tmp_path, monkeypatch, capsys):
    import jaxauv
    from jaxauv import cli

    seen = {}
    real = plotting.states_figure

    def spy(traj, title="", **kwargs):
        seen.update(kwargs)
        return real(traj, title, **kwargs)

    monkeypatch.setattr(plotting, "states_figure", spy)
    scen = tmp_path / "s.toml"
    scen.write_text("[environment]\npipe_diameter_m = 0.9\n[simulation]\nduration_s = 1.0\n"
                    "[sensors]\nenabled = false\n[setpoint]\npitch_deg = 5.0\n")
    assert cli.main(["simulate", "--scenario", str(scen), "--out", str(tmp_path / "run")]) == 0
    assert seen["pipe_radius"] == pytest.approx(0.45)
    vehicle, _ = jaxauv.load_scenario(str(scen))
    assert seen["hull_radius"] == float(vehicle.radius) == pytest.approx(0.05, rel=1e-5)  # A_f = 0.007854 m^2
    json.loads((tmp_path / "run" / "metrics.json").read_text())
