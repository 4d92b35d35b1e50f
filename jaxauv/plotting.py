"""Figures in the style of the paper's Figs. 9-11 (an edge module: matplotlib lives here only)."""

from __future__ import annotations

import io

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    _plt().close(fig)
    return buf.getvalue()


# Smallest y span of each states panel, in its plotted unit: a flat signal (1e-9 noise on an axis
# nobody stepped) is drawn as flat instead of being autoscaled to full height.
STATES_MIN_SPAN = {"surge": 0.02, "sway": 0.02, "heave": 0.02, "pitch": 1.0, "yaw": 1.0, "roll": 1.0}


def _floor_span(ax, values, min_span):
    """Set the y-limits to the data range, widened about its middle to at least ``min_span``."""
    v = np.concatenate([np.ravel(np.asarray(x, np.float64)) for x in values])
    v = v[np.isfinite(v)]
    lo, hi = (float(v.min()), float(v.max())) if v.size else (0.0, 0.0)
    pad = 0.05 * (hi - lo)
    lo, hi = lo - pad, hi + pad
    if hi - lo < min_span:
        mid = 0.5 * (lo + hi)
        lo, hi = mid - 0.5 * min_span, mid + 0.5 * min_span
    ax.set_ylim(lo, hi)


def states_figure(traj, title="", *, pipe_radius=None, hull_radius=None, as_png=True):
    """States against setpoints: surge rate, sway, heave, pitch, yaw, roll (PNG bytes, or the Figure).

    With ``pipe_radius`` and ``hull_radius`` [m] the sway and heave panels carry the pipe's limits:
    the offsets +-(R - r_hull) at which the hull's surface touches the wall at zero attitude (a
    tilted hull touches sooner).  Every panel spans at least :data:`STATES_MIN_SPAN`.
    """
    plt = _plt()
    t = np.asarray(traj.t)
    eta, nu, sp = np.asarray(traj.eta), np.asarray(traj.nu), np.asarray(traj.setpoint)
    panels = [
        ("surge", "surge rate [m/s]", nu[:, 0], sp[:, 0]),
        ("sway", "sway y [m]", eta[:, 1], sp[:, 1]),
        ("heave", "heave z [m] (down +)", eta[:, 2], sp[:, 2]),
        ("pitch", "pitch [deg]", np.degrees(eta[:, 4]), np.degrees(sp[:, 3])),
        ("yaw", "yaw [deg]", np.degrees(eta[:, 5]), np.degrees(sp[:, 4])),
        ("roll", "roll [deg]", np.degrees(eta[:, 3]), None),
    ]
    limit = None
    if pipe_radius is not None and hull_radius is not None:
        limit = float(pipe_radius) - float(hull_radius)
    fig, axes = plt.subplots(3, 2, figsize=(10, 8), sharex=True)
    for ax, (name, label, y, r) in zip(axes.T.ravel(), panels):
        ax.plot(t, y, label="state")
        shown = [y]
        if r is not None:
            ax.plot(t, r, "--", label="setpoint")
            shown.append(r)
        if limit is not None and name in ("sway", "heave"):
            for sign in (1.0, -1.0):
                ax.axhline(sign * limit, color="tab:red", ls=":", lw=1.2,
                           label=f"pipe wall at zero attitude (±{limit:.3g} m)" if sign > 0 else None)
            shown.append(np.array([-limit, limit]))
        _floor_span(ax, shown, STATES_MIN_SPAN[name])
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    # one legend for the figure, above the panels, where it covers no data and no label
    handles, labels = axes[1, 0].get_legend_handles_labels()
    fig.suptitle(title or "closed-loop response")
    fig.legend(handles, labels, loc="upper center", ncol=len(labels), fontsize=8, frameon=False,
               bbox_to_anchor=(0.5, 0.955))
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    return _png(fig) if as_png else fig


# Jets by station: fore J1-J3 and aft J4-J6 side by side, the surge jet J7 below.
_FLOW_GRID = ((0, 0), (1, 0), (2, 0), (0, 1), (1, 1), (2, 1))


def flows_figure(traj, title="", *, as_png=True):
    """Commanded and delivered flow of each jet [L/s], one small panel per jet (PNG bytes, or the Figure).

    Fore jets (J1-J3) on the left, aft jets (J4-J6) on the right, the surge jet J7 across the
    bottom; all panels share one flow scale so the pumps compare at a glance.
    """
    plt = _plt()
    t = np.asarray(traj.t)
    delivered = np.asarray(traj.pump_flows) * 1e3
    commanded = np.asarray(traj.flows) * 1e3
    top = max(float(np.nanmax(commanded)), float(np.nanmax(delivered)), 1e-6) * 1.08
    fig = plt.figure(figsize=(10, 7.5))
    grid = fig.add_gridspec(4, 2)
    axes = [fig.add_subplot(grid[r, c]) for r, c in _FLOW_GRID] + [fig.add_subplot(grid[3, :])]
    for i, ax in enumerate(axes):
        ax.plot(t, commanded[:, i], drawstyle="steps-post", lw=0.6, color="tab:gray", alpha=0.8,
                label="commanded")
        ax.plot(t, delivered[:, i], lw=1.2, color="tab:blue", label="delivered")
        ax.set_ylim(0.0, top)
        ax.set_xlim(float(t[0]), float(t[-1]))
        station = "fore" if i < 3 else ("aft" if i < 6 else "surge")
        ax.set_title(f"J{i + 1} ({station})", fontsize=9, loc="left", pad=2)
        ax.set_ylabel("flow [L/s]", fontsize=8)
        ax.tick_params(labelsize=8)
        ax.grid(True, alpha=0.3)
    for ax in axes[:6]:
        if ax not in (axes[2], axes[5]):
            ax.tick_params(labelbottom=False)
    axes[-1].set_xlabel("t [s]")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.suptitle(title or "jet flows")
    fig.legend(handles, labels, loc="upper center", ncol=2, fontsize=8, frameon=False, bbox_to_anchor=(0.5, 0.955))
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    return _png(fig) if as_png else fig


def comparison_figure(runs: dict, axes_to_plot, title="") -> bytes:
    """Several trajectories (label -> traj) overlaid, one panel per axis (PNG bytes)."""
    plt = _plt()
    fields = {"surge": ("nu", 0, 1.0, "surge rate [m/s]"), "sway": ("eta", 1, 1.0, "sway [m]"),
              "heave": ("eta", 2, 1.0, "heave [m]"), "pitch": ("eta", 4, 180 / np.pi, "pitch [deg]"),
              "yaw": ("eta", 5, 180 / np.pi, "yaw [deg]")}
    sp_index = {"surge": 0, "sway": 1, "heave": 2, "pitch": 3, "yaw": 4}
    fig, axes = plt.subplots(len(axes_to_plot), 1, figsize=(9, 2.2 * len(axes_to_plot)), sharex=True,
                             squeeze=False)
    for ax, name in zip(axes[:, 0], axes_to_plot):
        field, i, scale, label = fields[name]
        for lab, traj in runs.items():
            ax.plot(np.asarray(traj.t), np.asarray(getattr(traj, field))[:, i] * scale, label=lab)
        first = next(iter(runs.values()))
        ax.plot(np.asarray(first.t), np.asarray(first.setpoint)[:, sp_index[name]] * scale, "k--", lw=0.8,
                label="setpoint")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    axes[-1, 0].set_xlabel("t [s]")
    fig.suptitle(title)
    fig.tight_layout()
    return _png(fig)


def step_responses_figure(cases, title="") -> bytes:
    """Before/after step responses: ``cases`` is [(label, axes, traj_before, traj_after)] (PNG bytes).

    ``axes`` are the AXES indices stepped in that case; each gets a panel with
    the true state before and after tuning and the setpoint.
    """
    from .jets import AXES
    from .sensors import AXIS_STATE

    plt = _plt()
    panels = [(label, k, before, after) for label, axes, before, after in cases for k in axes]
    fig, axs = plt.subplots(len(panels), 1, figsize=(8, 2.4 * len(panels)), squeeze=False)
    for ax, (label, k, before, after) in zip(axs[:, 0], panels):
        field, i = AXIS_STATE[k]
        scale = 180.0 / np.pi if k >= 3 else 1.0
        for traj, style, name in ((before, ":", "before"), (after, "-", "after")):
            ax.plot(np.asarray(traj.t), np.asarray(getattr(traj, field))[:, i] * scale, style, label=name)
        ax.plot(np.asarray(after.t), np.asarray(after.setpoint)[:, k] * scale, "k--", lw=0.8, label="setpoint")
        unit = {"surge": "m/s", "sway": "m", "heave": "m"}.get(AXES[k], "deg")
        ax.set_ylabel(f"{AXES[k]} [{unit}]")
        ax.set_title(label, fontsize=9)
        ax.grid(True, alpha=0.3)
    axs[0, 0].legend(loc="best", fontsize=8)
    axs[-1, 0].set_xlabel("t [s]")
    fig.suptitle(title or "step responses before and after tuning (hard logic, sensors on)")
    fig.tight_layout()
    return _png(fig)


def loss_figure(history, title="", *, as_png=True):
    """Surrogate loss against optimiser step (rejected steps marked) (PNG bytes, or the Figure)."""
    plt = _plt()
    from matplotlib.ticker import MaxNLocator

    steps = [h["step"] for h in history if h["accepted"]]
    loss = [h["loss"] for h in history if h["accepted"]]
    bad = [h["step"] for h in history if not h["accepted"]]
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.semilogy(steps, loss, label="surrogate loss")
    if bad:
        ax.plot(bad, [min(loss) if loss else 1.0] * len(bad), "rx", label="rejected (non-finite)")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # steps are whole numbers
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title or "tuning loss")
    fig.tight_layout()
    return _png(fig) if as_png else fig


def triangulation_figure(fix_uncalibrated, fix_calibrated, pipe_radius, *, hull_radius=0.05, truth=(0.0, 0.0),
                         title="", as_png=True):
    """The sonar dry test: the geometry at pipe scale beside the fix errors in millimetres.

    ``fix_*`` are (n, 2) valid (y, z) fixes [m] of a vehicle held at ``truth``; the cross-section
    is drawn seen from behind (up = -z).  At pipe scale millimetre errors are invisible, so the
    two right-hand panels show each record's error from the truth [mm] on one common scale.
    """
    plt = _plt()
    th = np.linspace(0.0, 2.0 * np.pi, 200)
    R, r = float(pipe_radius), float(hull_radius)
    truth = np.asarray(truth, np.float64)
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.6), gridspec_kw={"width_ratios": [1.2, 1, 1]})
    geo = axes[0]
    geo.plot(R * np.cos(th), R * np.sin(th), "k-", lw=1, label="pipe wall")
    geo.plot(truth[0] + r * np.cos(th), -truth[1] + r * np.sin(th), "g--", lw=0.8, label="true hull")
    records = (("uncalibrated", np.asarray(fix_uncalibrated, np.float64), "tab:orange"),
               ("calibrated (constant bias)", np.asarray(fix_calibrated, np.float64), "tab:blue"))
    for label, f, colour in records:
        geo.plot(f[:, 0], -f[:, 1], ".", ms=1, alpha=0.3, color=colour, label=f"{label} fixes")
    geo.set_aspect("equal")
    geo.set_xlabel("sway y [m]")
    geo.set_ylabel("up -z [m]")
    geo.set_title("geometry (pipe scale)", fontsize=10)
    geo.grid(True, alpha=0.3)
    geo.legend(fontsize=7, loc="lower left", markerscale=8)
    errors = [(label, 1e3 * (f - truth) * np.array([1.0, -1.0]), colour) for label, f, colour in records]
    reach = max(float(np.max(np.abs(e))) for _, e, _ in errors) * 1.1
    for ax, (label, e, colour) in zip(axes[1:], errors):
        bias = e.mean(axis=0)
        ax.plot(e[:, 0], e[:, 1], ".", ms=1.5, alpha=0.3, color=colour)
        ax.plot([bias[0]], [bias[1]], "kx", ms=9, mew=2, label=f"mean ({bias[0]:+.1f}, {-bias[1]:+.1f}) mm")
        ax.axhline(0.0, color="k", lw=0.5)
        ax.axvline(0.0, color="k", lw=0.5)
        ax.set_xlim(-reach, reach)
        ax.set_ylim(-reach, reach)
        ax.set_aspect("equal")
        ax.set_xlabel("sway error [mm]")
        ax.set_ylabel("up error (-z) [mm]")
        ax.set_title(f"{label}: error from the truth", fontsize=10)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="upper right", title="(y, z) bias", title_fontsize=7)
    fig.suptitle(title or "sonar dry test, cross-section seen from behind")
    fig.tight_layout()
    return _png(fig) if as_png else fig
