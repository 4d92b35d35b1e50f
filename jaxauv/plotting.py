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


def states_figure(traj, title="") -> bytes:
    """States against setpoints: surge rate, sway, heave, pitch, yaw, roll (PNG bytes)."""
    plt = _plt()
    t = np.asarray(traj.t)
    eta, nu, sp = np.asarray(traj.eta), np.asarray(traj.nu), np.asarray(traj.setpoint)
    panels = [
        ("surge rate [m/s]", nu[:, 0], sp[:, 0]),
        ("sway y [m]", eta[:, 1], sp[:, 1]),
        ("heave z [m] (down +)", eta[:, 2], sp[:, 2]),
        ("pitch [deg]", np.degrees(eta[:, 4]), np.degrees(sp[:, 3])),
        ("yaw [deg]", np.degrees(eta[:, 5]), np.degrees(sp[:, 4])),
        ("roll [deg]", np.degrees(eta[:, 3]), None),
    ]
    fig, axes = plt.subplots(3, 2, figsize=(10, 8), sharex=True)
    for ax, (label, y, r) in zip(axes.T.ravel(), panels):
        ax.plot(t, y, label="state")
        if r is not None:
            ax.plot(t, r, "--", label="setpoint")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    axes[0, 0].legend(loc="best", fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle(title or "closed-loop response")
    fig.tight_layout()
    return _png(fig)


def flows_figure(traj, title="") -> bytes:
    """Delivered flow of each of the seven jets [L/s] (PNG bytes)."""
    plt = _plt()
    t = np.asarray(traj.t)
    q = np.asarray(traj.pump_flows) * 1e3
    fig, ax = plt.subplots(figsize=(10, 4))
    for i in range(q.shape[1]):
        ax.plot(t, q[:, i], label=f"J{i + 1}")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("flow [L/s]")
    ax.grid(True, alpha=0.3)
    ax.legend(ncol=7, fontsize=8, loc="upper right")
    ax.set_title(title or "jet flows")
    fig.tight_layout()
    return _png(fig)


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


def loss_figure(history, title="") -> bytes:
    """Surrogate loss against optimiser step (rejected steps marked) (PNG bytes)."""
    plt = _plt()
    steps = [h["step"] for h in history if h["accepted"]]
    loss = [h["loss"] for h in history if h["accepted"]]
    bad = [h["step"] for h in history if not h["accepted"]]
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.semilogy(steps, loss, label="surrogate loss")
    if bad:
        ax.plot(bad, [min(loss) if loss else 1.0] * len(bad), "rx", label="rejected (non-finite)")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title or "tuning loss")
    fig.tight_layout()
    return _png(fig)
