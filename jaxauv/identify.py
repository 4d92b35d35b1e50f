"""Identification of parameters the paper does not print, by gradients through the simulator.

:func:`fit_jet_geometry` fits the orifice areas A_1 (J1-J6), A_7 (J7) and the
lever L_J to the open-loop steady velocities of Table V.  It solves the
least-squares problem on relative errors in log-parameters with
Levenberg-Marquardt, the Jacobian coming from ``jax.jacfwd`` through the
open-loop rollouts (three tangents, one forward pass each).

:func:`fit_coefficients` fits the Table II coefficients (and optionally the
same jet geometry) to logged trajectories in the ``trajectory.csv`` format, by
multiple shooting: the log is cut into short windows, each window's initial
state is estimated along with the coefficients, and the logged pump flows are
replayed through the plant (see docs/model.md, "Identification from logs").
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._util import wrap_angle
from .dynamics import PlantInput, PlantState, derivatives, plant_constants
from .integrator import rk4_step_rolled
from .openloop import TABLE_V, openloop_velocities
from .vehicle import TABLE_II_NAMES, Vehicle

#: Names of the jet-geometry parameters, as the scenario's [vehicle] keys take them.
GEOMETRY_KEYS = ("A_1_m2", "A_7_m2", "L_J_m")


def levenberg_marquardt(residual, x0, *, iterations=12, damping=1e-3, linearise=None, solve=None, rtol=0.0):
    """Minimise ``|residual(x)|^2`` by Levenberg-Marquardt with the Jacobian from ``jax.jacfwd``.

    Few parameters and a residual that is a whole simulation: forward mode (one
    tangent per parameter) is the cheap Jacobian here.  Marquardt's diagonal
    scaling (plus 1e-12, so a parameter the data do not touch stays put) makes
    the step unit-free.  Returns ``(x, cost_history)``.

    A problem with structure may pass ``linearise(x) -> (r, jac)`` (then
    ``residual`` is unused) and ``solve(jac, r, lam) -> step``, the damped
    Gauss-Newton step with the same Marquardt scaling (:func:`fit_coefficients`
    does, for its block-sparse Jacobian).  ``rtol`` > 0 stops once a step
    changes the cost by less than that fraction (up or down): converged.
    """
    if linearise is None:
        linearise = jax.jit(lambda x: (residual(x), jax.jacfwd(residual)(x)))
    solve = _dense_step if solve is None else solve
    x = x0
    r, J = linearise(x)
    cost, lam = float(r @ r), damping
    history = [cost]
    for _ in range(iterations):
        step = solve(J, r, lam)
        r_new, J_new = linearise(x + step)
        cost_new = float(r_new @ r_new)
        converged = abs(cost - cost_new) < rtol * cost  # no progress left either way
        if np.isfinite(cost_new) and cost_new < cost:
            x, r, J, cost, lam = x + step, r_new, J_new, cost_new, lam * 0.3
        else:
            lam *= 10.0
        history.append(cost)
        if converged:
            break
    return x, history


@jax.jit
def _dense_step(J, r, lam):
    A = J.T @ J
    return -jnp.linalg.solve(A + lam * jnp.diag(jnp.diag(A) + 1e-12), J.T @ r)


def with_geometry(vehicle: Vehicle, area_side, area_surge, lever) -> Vehicle:
    """The vehicle with new A_1 (J1-J6), A_7 and L_J (the switching table is scale-free: kept)."""
    area = jnp.concatenate([jnp.full(6, area_side), jnp.reshape(area_surge, (1,))]).astype(vehicle.jets.area.dtype)
    return eqx.tree_at(lambda v: (v.jets.area, v.jets.lever), vehicle,
                       (area, jnp.asarray(lever, vehicle.jets.lever.dtype)))


def fit_jet_geometry(vehicle: Vehicle, targets=TABLE_V, *, initial=(2.0e-5, 1.4e-5, 0.3), iterations=12,
                     duration=40.0, dt=0.01):
    """Fit (A_1, A_7, L_J) so that the open-loop velocities match ``targets`` (SI, Table V order).

    Returns ``(params, history)``: params a dict keyed by :data:`GEOMETRY_KEYS`,
    history a list of (iteration, cost) with cost = sum of squared relative errors.
    """
    targets = jnp.asarray(targets, vehicle.mass.dtype)

    def residual(logp):
        p = jnp.exp(logp)
        vel = openloop_velocities(with_geometry(vehicle, p[0], p[1], p[2]), duration=duration, dt=dt)
        return vel / targets - 1.0

    logp, costs = levenberg_marquardt(residual, jnp.log(jnp.asarray(initial, vehicle.mass.dtype)),
                                      iterations=iterations)
    history = list(enumerate(costs))
    p = np.exp(np.asarray(logp, np.float64))
    return dict(zip(GEOMETRY_KEYS, (float(x) for x in p))), history


# --- Table II coefficients (and jet geometry) from logged trajectories ---------------------------------

#: The logged channels the fit compares, in state order (eta, then nu): the trajectory.csv columns.
CHANNELS = ("x_m", "y_m", "z_m", "roll_deg", "pitch_deg", "yaw_deg", "u_mps", "v_mps", "w_mps",
            "p_dps", "q_dps", "r_dps")
_FLOW_COLUMNS = tuple(f"Q{i}_lps" for i in range(1, 8))
_ANGLES = slice(3, 6)
#: Smallest per-channel noise level the weights assume [SI], so a noiseless channel cannot dominate.
NOISE_FLOOR = 1e-6
#: Sampling jitter accepted, as a fraction of the log's median period: each tick is replayed over its own
#: logged duration; a longer step is a gap (no fit window spans it), a shorter one is refused.
JITTER_FRACTION = 0.25


@dataclasses.dataclass(frozen=True)
class LogData:
    """One log in SI units, validated: what :func:`fit_coefficients` needs from a ``trajectory.csv``."""

    states: np.ndarray
    """(N, 12) eta then nu at the start of each tick [m, rad, m/s, rad/s]."""
    flows: np.ndarray
    """(N, 7) pump flows delivered at the start of each tick [m^3/s]."""
    period: float
    """Median sample period of the log [s]."""
    source: str = "log"
    """Name used in error messages (the file)."""
    steps: np.ndarray | None = None
    """(N-1,) logged duration of each tick [s] (None: all ``period``)."""
    current: np.ndarray | None = None
    """(3,) water current the log records (earth frame) [m/s], or None when it records none."""
    wall_force: np.ndarray | None = None
    """(N,) peak pipe-wall contact force over each tick [N] (None: the log records none)."""

    def tick_durations(self) -> np.ndarray:
        n = self.states.shape[0] - 1
        return np.full(n, self.period) if self.steps is None else np.asarray(self.steps, np.float64)


def log_data(columns, *, source="log") -> LogData:
    """A :class:`LogData` from the columns ``io.read_trajectory_csv`` returns (file units: degrees, L/s).

    Time: the fit replays each tick over its logged duration, so sampling
    jitter up to :data:`JITTER_FRACTION` of the median period is fine; a
    longer step is a gap that no fit window spans; time that does not increase
    or a step shorter than the jitter allows is refused.  A ``current_mps``
    entry (the log's ``# current_mps`` line) is kept as the log's current.
    Raises ``ValueError`` whose message is ``source: row R: column: what is
    wrong`` (R the file's line when the columns carry ``first_row``, else the
    sample index).
    """
    for name in ("t_s",) + CHANNELS + _FLOW_COLUMNS:
        if name not in columns:
            raise ValueError(f"{source}: {name}: missing column")
    col = {name: np.asarray(columns[name], np.float64).ravel() for name in ("t_s",) + CHANNELS + _FLOW_COLUMNS}
    n = col["t_s"].size
    first = int(columns.get("first_row", 0))
    where = (lambda i: f"row {first + i}") if "first_row" in columns else (lambda i: f"sample {i}")  # noqa: E731
    for name, values in col.items():
        if values.size != n:
            raise ValueError(f"{source}: {name}: {values.size} values, t_s has {n}")
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size:
            raise ValueError(f"{source}: {where(bad[0])}: {name}: non-finite value {values[bad[0]]}")
    if n < 3:
        raise ValueError(f"{source}: t_s: {n} samples; a fit needs at least 3")
    steps = np.diff(col["t_s"])
    back = np.flatnonzero(steps <= 0)
    if back.size:
        i = back[0] + 1
        raise ValueError(f"{source}: {where(i)}: t_s: time does not increase ({col['t_s'][i - 1]:.9g} s, "
                         f"then {col['t_s'][i]:.9g} s)")
    period = float(np.median(steps))
    short = np.flatnonzero(steps < (1.0 - JITTER_FRACTION) * period)
    if short.size:
        i = short[0] + 1
        raise ValueError(f"{source}: {where(i)}: t_s: a step of {steps[i - 1]:.6g} s, shorter than the "
                         f"{100 * JITTER_FRACTION:g} % jitter allowed around the {period:.6g} s period")
    for name in _FLOW_COLUMNS:
        low = np.flatnonzero(col[name] < -1e-9)
        if low.size:
            raise ValueError(f"{source}: {where(low[0])}: {name}: negative pump flow {col[name][low[0]]} L/s")
    states = np.stack([col[c] for c in CHANNELS], axis=1)
    states[:, 3:6] = np.radians(states[:, 3:6])
    states[:, 9:12] = np.radians(states[:, 9:12])
    flows = np.stack([col[c] for c in _FLOW_COLUMNS], axis=1) * 1e-3
    current = None if "current_mps" not in columns else np.asarray(columns["current_mps"], np.float64).reshape(3)
    wall = None if "wall_force_n" not in columns else np.asarray(columns["wall_force_n"], np.float64).ravel()
    if wall is not None and wall.size != n:
        raise ValueError(f"{source}: wall_force_n: {wall.size} values, t_s has {n}")
    return LogData(states=states, flows=flows, period=period, source=source, steps=steps, current=current,
                   wall_force=wall)


def gaps(log: LogData) -> np.ndarray:
    """Indices k of the ticks k -> k+1 longer than the jitter allows (no fit window spans them)."""
    return np.flatnonzero(log.tick_durations() > (1.0 + JITTER_FRACTION) * log.period)


def wall_ticks(log: LogData) -> np.ndarray:
    """Indices k of the ticks k -> k+1 in which the pipe wall pushed the hull (no fit window spans them).

    The replay models the water's forces only; a tick with a wall contact force
    would be fitted as hydrodynamics, so it ends a window like a gap does.
    """
    if log.wall_force is None:
        return np.zeros(0, int)
    return np.flatnonzero(np.asarray(log.wall_force[:-1]) > 0.0)


def noise_levels(states) -> np.ndarray:
    """(12,) white-noise standard deviation of each channel, estimated from its second differences.

    For white noise of deviation s on a signal that is smooth at the sample
    rate, x[k+1] - 2 x[k] + x[k-1] has deviation s sqrt(6); the median absolute
    deviation (times 1.4826) makes the estimate ignore the few samples where
    the pumps switch.  Floored at :data:`NOISE_FLOOR`.
    """
    x = np.asarray(states, np.float64)
    d2 = x[2:] - 2.0 * x[1:-1] + x[:-2]
    d2[:, _ANGLES] = np.angle(np.exp(1j * d2[:, _ANGLES]))
    mad = np.median(np.abs(d2 - np.median(d2, axis=0)), axis=0)
    return np.maximum(1.4826 * mad / np.sqrt(6.0), NOISE_FLOOR)


def _substeps(period, dt):
    n = max(1, int(np.ceil(period / dt - 1e-9)))
    return n, period / n


def commanded_flows(flows, vehicle: Vehicle, period, dt=0.05, durations=None):
    """(N-1, 7) commanded flows [m^3/s] that take each logged delivered flow to the next one.

    The pump lag is linear with the command held over a tick, so one tick of
    ``n`` RK4 steps of ``h`` maps Q[k] to Q[k+1] = a Q[k] + (1 - a) Qc[k] with
    a = R(-h/tau)^n, R RK4's amplification factor; solved for Qc[k].  Replaying
    Qc through the same integrator reproduces the logged flows exactly.
    ``durations`` (N-1,) [s] are the ticks' logged lengths (default all
    ``period``); ``n`` comes from ``period``, ``h`` from each tick's length.
    """
    n, h = _substeps(period, dt)
    if durations is not None:
        h = np.asarray(durations, np.float64)[:, None] / n
    z = -h / float(vehicle.pumps.time_constant)
    a = (1.0 + z + z * z / 2.0 + z**3 / 6.0 + z**4 / 24.0) ** n
    q = np.asarray(flows, np.float64)
    command = (q[1:] - a * q[:-1]) / (1.0 - a)
    return np.clip(command, 0.0, float(vehicle.pumps.max_flow))


def apply_coefficients(vehicle: Vehicle, values) -> Vehicle:
    """The vehicle with Table II coefficients and jet geometry from a dict (either sign, SI).

    ``values`` takes what :func:`fit_coefficients` returns (or a scenario's
    [vehicle] keys of those names); names it lacks keep the vehicle's values.
    """
    unknown = [k for k in values if k not in TABLE_II_NAMES and k not in GEOMETRY_KEYS]
    if unknown:
        raise ValueError(f"{unknown[0]}: not a Table II coefficient or jet-geometry key")
    names = [k for k in TABLE_II_NAMES if k in values]
    dtype = vehicle.mass.dtype
    hydro = eqx.tree_at(lambda h: [getattr(h, k) for k in names], vehicle.hydro,
                        [-jnp.abs(jnp.asarray(values[k], dtype)) for k in names])
    vehicle = eqx.tree_at(lambda v: v.hydro, vehicle, hydro)
    if any(k in values for k in GEOMETRY_KEYS):
        current = (vehicle.jets.area[0], vehicle.jets.area[6], vehicle.jets.lever)
        vehicle = with_geometry(vehicle, *(jnp.asarray(values[k], dtype) if k in values else c
                                           for k, c in zip(GEOMETRY_KEYS, current)))
    return vehicle


#: Everything :func:`fit_coefficients` can fit, in the order of its parameter vector.
FIT_KEYS = tuple(TABLE_II_NAMES) + GEOMETRY_KEYS
_CHUNK = 6  # windows per compiled call (padded), so every log length shares one compile


def _parameter_values(vehicle):
    """(10,) magnitudes of :data:`FIT_KEYS` in the vehicle [SI]."""
    h = vehicle.hydro
    return jnp.stack([-getattr(h, k) for k in TABLE_II_NAMES]
                     + [vehicle.jets.area[0], vehicle.jets.area[6], vehicle.jets.lever])


def _with_parameters(vehicle, mags):
    """The vehicle with the (10,) magnitudes of :data:`FIT_KEYS`."""
    return apply_coefficients(vehicle, {k: mags[i] for i, k in enumerate(FIT_KEYS)})


def _window_residual(theta, delta, vehicle, free, obs, flow0, command, scale, current, h, n):
    """Scaled prediction error over one window, (W * 12,); the first row is the start-state offset.

    ``theta`` (10,) log-magnitudes (used where ``free``, the vehicle's values
    elsewhere), ``delta`` (12,) the start state's offset from the logged
    sample in units of ``scale``, the per-channel noise level; ``h`` (W-1,)
    each tick's RK4 step (its logged length / ``n``), ``current`` (3,) the
    window's water current.
    """
    mags = jnp.where(free, jnp.exp(theta), _parameter_values(vehicle))
    consts = plant_constants(_with_parameters(vehicle, mags))
    x0 = obs[0] + scale * delta

    def tick(state, xs):
        flow_command, hk = xs
        inputs = PlantInput(flow_command=flow_command, current=current)
        # plant_substeps' RK4 with its stages rolled: the same numbers, half the compile time under jacfwd
        substep = lambda x, _: (rk4_step_rolled(lambda y: derivatives(consts, y, inputs), x, hk), None)  # noqa: E731
        state, _ = jax.lax.scan(substep, state, None, length=n)
        return state, jnp.concatenate([state.eta, state.nu])

    _, pred = jax.lax.scan(tick, PlantState(eta=x0[:6], nu=x0[6:], flows=flow0), (command, h))
    err = jnp.concatenate([x0[None], pred]) - obs
    err = jnp.concatenate([err[:, :3], wrap_angle(err[:, _ANGLES]), err[:, 6:]], axis=1)
    return (err / scale).ravel()


@eqx.filter_jit
def _chunk_normal_equations(theta, delta, vehicle, free, chunk, n):
    """Residual and Gauss-Newton blocks of one chunk of windows (a fixed number, so one compile serves all).

    Each window depends on theta and on its own 12 start offsets only, so its
    Jacobian is ``jacfwd`` with 22 tangents, ``vmap``ped over the windows, and
    J^T J has an arrow shape.  Returns the residual (w, R) and the blocks
    J_t^T J_t (10, 10), J_t^T J_d (w, 10, 12), J_d^T J_d (w, 12, 12),
    J_t^T r (10,), J_d^T r (w, 12).  ``weight`` is 1 for a real window, 0 for padding.
    """
    obs, flow0, command, scale, weight, h, current = chunk

    def one(d, o, q0, c, s, wt, hw, cw):
        f = lambda th, dl: wt * _window_residual(th, dl, vehicle, free, o, q0, c, s, cw, hw, n)  # noqa: E731
        return f(theta, d), jax.jacfwd(f, argnums=(0, 1))(theta, d)

    r, (jt, jd) = jax.vmap(one)(delta, obs, flow0, command, scale, weight, h, current)
    jt = jt * free  # a held parameter gets a zero column
    return (r, jnp.einsum("wri,wrj->ij", jt, jt), jnp.einsum("wri,wrj->wij", jt, jd),
            jnp.einsum("wri,wrj->wij", jd, jd), jnp.einsum("wri,wr->i", jt, r), jnp.einsum("wri,wr->wi", jd, r))


def _normal_equations(x, vehicle, free, data, n):
    """``(r, blocks)`` over all windows, chunk by chunk; blocks as :func:`_chunk_normal_equations`, summed."""
    windows = data[0].shape[0]
    theta, delta = x[:10], np.asarray(x[10:]).reshape(windows, 12)
    parts = [_chunk_normal_equations(theta, jnp.asarray(delta[a:a + _CHUNK]), vehicle, free,
                                     tuple(d[a:a + _CHUNK] for d in data), n)
             for a in range(0, windows, _CHUNK)]
    r, att, atd, add, gt, gd = (np.concatenate([np.asarray(p[i]) for p in parts]) if i not in (1, 4)
                                else sum(np.asarray(p[i]) for p in parts) for i in range(6))
    return r.ravel(), (att, atd, add, gt, gd)


def _block_step(blocks, r, lam):
    """The damped Gauss-Newton step for [theta; delta_1..delta_w], the window offsets eliminated.

    The Schur complement on theta gives exactly the dense solve with
    Marquardt's scaling, at a cost linear in the number of windows.  A held
    parameter's column is zero: the 1e-12 floor gives it a zero step.
    """
    att, atd, add, gt, gd = blocks
    att = att + lam * np.diag(np.diag(att) + 1e-12)
    add = add + lam * (np.diagonal(add, axis1=1, axis2=2) + 1e-12)[:, :, None] * np.eye(12)
    inv_adt = np.linalg.solve(add, np.swapaxes(atd, 1, 2))  # (w, 12, 10)
    inv_gd = np.linalg.solve(add, gd[..., None])[..., 0]
    schur = att - np.einsum("wij,wjk->ik", atd, inv_adt)
    step_t = -np.linalg.solve(schur, gt - np.einsum("wij,wj->i", atd, inv_gd))
    step_d = -(inv_gd + np.einsum("wjk,k->wj", inv_adt, step_t))
    return np.concatenate([step_t, step_d.ravel()])


def _theta_information(blocks, real):
    """Gauss-Newton information matrix of theta with the real windows' offsets marginalised (Schur complement)."""
    att, atd, add, _, _ = blocks
    atd, add = atd[real], add[real]
    return att - np.einsum("wij,wjk->ik", atd, np.linalg.solve(add, np.swapaxes(atd, 1, 2)))


def fit_coefficients(logs, vehicle: Vehicle, *, names=tuple(TABLE_II_NAMES), geometry=False,
                     current=None, window_s=10.0, dt=0.05, noise=None, prior_factor=10.0,
                     iterations=30, rtol=1e-8, sources=None):
    """Fit Table II coefficients (and, with ``geometry``, A_1, A_7, L_J) to logged trajectories.

    ``logs`` are column dicts as :func:`jaxauv.io.read_trajectory_csv` returns
    them (file units) or :class:`LogData`; ``sources`` names them in error
    messages (the file names).  ``vehicle`` holds every parameter that is not
    fitted and the start values of those that are (their magnitudes must be
    > 0: the fit runs in log-magnitudes, so a sign cannot flip).  Float64: the
    vehicle's leaves must be float64 (build it with ``jax_enable_x64`` on).

    Residual (multiple shooting): each log is cut into windows of
    ``window_s`` (a trailing part shorter than a window is not used); from each
    window's start state the logged pump flows (delivered flows turned back
    into the held commands by inverting the pump lag, :func:`commanded_flows`)
    are replayed through the plant (RK4, step <= ``dt``; 0.05 s gives
    the same fit as the simulator's 0.01 s to 1e-5, at a fifth of the cost),
    and the predicted eta, nu at every tick are compared with
    the log, each channel divided by its noise level (``noise``: (12,) in SI
    units, m, rad, m/s, rad/s, in :data:`CHANNELS` order; by default estimated
    per log by :func:`noise_levels`).
    The start state of each window is fitted too, tied to its logged sample by
    the same weights, so noise in the logged states does not bias the
    coefficients (output error, not equation error).

    A weak prior ties each fitted log-magnitude to its start value with a
    standard deviation of ``log(prior_factor)`` (a factor of 10 by default):
    negligible wherever the logs carry information (a 1 % standard error is
    ~5e4 times more informative), it keeps a coefficient the logs do not excite
    near its start instead of letting it wander off in an almost flat
    direction.  Such coefficients are listed in ``info["undetermined"]``.

    The water current is not identified: it is taken as known and constant per
    log, earth frame [m/s].  ``current=None`` (default) uses each log's
    recorded current (its ``# current_mps`` line) and still water for a log
    that records none; a given ``current`` (3,) is used for the logs that
    record none and must agree with those that do (a contradiction is an error).

    Returns ``(values, info)``.  ``values`` is JSON-ready and keyed as a
    scenario's [vehicle] section takes it: all seven Table II names (fitted or
    held) with SNAME signs (<= 0, SI), plus :data:`GEOMETRY_KEYS` when
    ``geometry``.  ``info`` holds diagnostics (start values, cost history,
    iterations, relative standard errors and correlations from J^T J, the
    coefficients the logs leave undetermined, the noise levels); it is not part
    of a [vehicle] section.
    """
    names = tuple(names)
    for k in names:
        if k not in TABLE_II_NAMES:
            raise ValueError(f"{k}: not a Table II coefficient (known: {', '.join(TABLE_II_NAMES)})")
    keys = [k for k in FIT_KEYS if k in names or (geometry and k in GEOMETRY_KEYS)]
    if not keys:
        raise ValueError("nothing to fit: give Table II names or geometry=True")
    if vehicle.mass.dtype != jnp.float64:
        raise ValueError("fit_coefficients runs in float64: enable jax_enable_x64 before building the vehicle")
    if not (np.isfinite(window_s) and window_s > 0) or not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"window_s and dt must be finite and > 0, got {window_s}, {dt}")
    logs = list(logs)
    if not logs:
        raise ValueError("fit_coefficients needs at least one log")
    sources = [f"log {i}" for i in range(len(logs))] if sources is None else list(sources)
    logs = [lg if isinstance(lg, LogData) else log_data(lg, source=src) for lg, src in zip(logs, sources)]
    start = np.asarray(_parameter_values(vehicle), np.float64)
    free = np.array([k in keys for k in FIT_KEYS])
    if not (np.isfinite(prior_factor) and prior_factor > 1):
        raise ValueError(f"prior_factor must be finite and > 1, got {prior_factor}")
    for k, v in zip(FIT_KEYS, start):
        if k in keys and not (np.isfinite(v) and v > 0):
            raise ValueError(f"{k}: start value {v} must be finite and nonzero (the fit works in log-magnitude)")

    currents = [_log_current(lg, current) for lg in logs]
    data, noise_info, steps = _windows(logs, vehicle, window_s, dt, noise, currents)
    n, _ = _substeps(logs[0].period, dt)
    windows = int(np.sum(data[4]))
    theta0 = np.where(free, np.log(np.where(free, start, 1.0)), 0.0)
    prior = free / np.log(prior_factor)  # 1 / prior standard deviation of each log-magnitude (0: held)
    recent = []

    def linearise(x):
        r, (att, atd, add, gt, gd) = _normal_equations(x, vehicle, jnp.asarray(free), data, n)
        r_prior = prior * (x[:10] - theta0)
        out = (np.concatenate([r, r_prior]), (att + np.diag(prior**2), atd, add, gt + prior * r_prior, gd))
        recent[:] = recent[-1:] + [(x, out)]
        return out

    x0 = np.concatenate([theta0, np.zeros(12 * data[0].shape[0])])
    x, history = levenberg_marquardt(None, x0, iterations=iterations, linearise=linearise, solve=_block_step,
                                     rtol=rtol)
    r, blocks = next((out for xi, out in recent if xi is x), None) or linearise(x)
    r = r[:-10]  # the data part
    sel = np.flatnonzero(free)
    rows = windows * steps * 12
    scale2 = float(r @ r) / max(rows - len(sel) - 12 * windows, 1)
    cov = np.linalg.inv(_theta_information(blocks, np.asarray(data[4]) > 0)[np.ix_(sel, sel)]) * scale2
    std = np.sqrt(np.diag(cov))
    corr = cov / np.outer(std, std)

    fitted = {FIT_KEYS[i]: float(np.exp(x[i])) for i in sel}
    values = {k: (-fitted[k] if k in fitted else float(getattr(vehicle.hydro, k))) for k in TABLE_II_NAMES}
    values.update({k: fitted[k] for k in GEOMETRY_KEYS if geometry})
    info = {
        "fitted": keys,
        "start": {k: (-float(v) if k in TABLE_II_NAMES else float(v)) for k, v in zip(FIT_KEYS, start) if k in keys},
        "relative_std_error": dict(zip(keys, (float(s) for s in std))),
        "undetermined": [k for k, s in zip(keys, std) if s > 0.3 * np.log(prior_factor)],
        "correlation": [[float(c) for c in row] for row in corr],
        "cost_history": [float(c) for c in history],
        "iterations": len(history) - 1,
        "rms_scaled_residual": float(np.sqrt(float(r @ r) / rows)),
        "windows": windows, "window_s": steps * logs[0].period, "samples": windows * steps,
        "noise": [dict(zip(CHANNELS, _file_units(s))) for s in noise_info],
        "current_mps": [[float(c) for c in cur] for cur in currents],
        "gaps": {lg.source: [int(k) for k in gaps(lg)] for lg in logs if gaps(lg).size},
        "wall_contact_ticks": {lg.source: int(wall_ticks(lg).size) for lg in logs if wall_ticks(lg).size},
    }
    return values, info


def _log_current(log: LogData, given):
    """The current a log is fitted with: its own record, else ``given``, else still water."""
    if given is not None:
        given = np.asarray(given, np.float64).reshape(3)
        if not np.all(np.isfinite(given)):
            raise ValueError(f"current: must be finite, got {given.tolist()}")
    if log.current is None:
        return np.zeros(3) if given is None else given
    if given is not None and not np.allclose(given, log.current, rtol=0.0, atol=1e-9):
        raise ValueError(f"{log.source}: current_mps: the log records {log.current.tolist()} m/s, "
                         f"the fit was given {given.tolist()} m/s; drop the option or fix the log")
    return np.asarray(log.current, np.float64)


def _windows(logs, vehicle, window_s, dt, noise, currents):
    """Stacked window data (obs, flow0, command, scale, weight, h, current), padded to a multiple of the bucket.

    Windows are cut inside the stretches between gaps (:func:`gaps`), each
    tick replayed over its logged length.
    """
    period = logs[0].period
    steps = max(2, int(round(window_s / period)))
    n, h_nominal = _substeps(period, dt)
    obs, flow0, command, scale, hs, cur, noise_info = [], [], [], [], [], [], []
    for lg, current in zip(logs, currents):
        if abs(lg.period - period) > 1e-3 * period:
            raise ValueError(f"{lg.source}: t_s: sample period {lg.period:.6g} s differs from the first log's "
                             f"{period:.6g} s")
        s = noise_levels(lg.states) if noise is None else np.broadcast_to(np.asarray(noise, np.float64), (12,))
        if not (np.all(np.isfinite(s)) and np.all(s > 0)):
            raise ValueError(f"noise: expected 12 finite levels > 0, got {s}")
        noise_info.append(s)
        durations = lg.tick_durations()
        cmd = commanded_flows(lg.flows, vehicle, period, dt, durations)
        breaks = np.union1d(gaps(lg), wall_ticks(lg))
        bounds = np.concatenate([[0], breaks + 1, [lg.states.shape[0]]])
        count = 0
        for lo, hi in zip(bounds[:-1], bounds[1:]):
            for a in range(lo, hi - steps + 1, steps):
                obs.append(lg.states[a:a + steps])
                flow0.append(lg.flows[a])
                command.append(cmd[a:a + steps - 1])
                hs.append(durations[a:a + steps - 1] / n)
                scale.append(s)
                cur.append(current)
                count += 1
        if count == 0 and len(bounds) == 2:
            raise ValueError(f"{lg.source}: t_s: {lg.states.shape[0]} samples, shorter than one window of "
                             f"{steps} samples ({window_s} s)")
        if count == 0:
            raise ValueError(f"{lg.source}: t_s: no stretch of {steps} samples ({window_s} s) without a gap "
                             f"or a wall contact (wall_force_n > 0); a log needs at least one whole window")
    weight = [1.0] * len(obs)
    while len(obs) % _CHUNK:
        obs.append(np.zeros_like(obs[0]))
        flow0.append(np.zeros_like(flow0[0]))
        command.append(np.zeros_like(command[0]))
        hs.append(np.full(steps - 1, h_nominal))
        scale.append(np.ones(12))
        cur.append(np.zeros(3))
        weight.append(0.0)
    data = tuple(jnp.asarray(np.stack(a), jnp.float64) for a in (obs, flow0, command, scale, weight, hs, cur))
    return data, noise_info, steps


def _file_units(sigma):
    s = np.asarray(sigma, np.float64).copy()
    s[3:6], s[9:12] = np.degrees(s[3:6]), np.degrees(s[9:12])
    return [float(x) for x in s]


#: Largest RMS scaled residual (1 = the logs' own noise level) of a fit that is offered for use.
RESIDUAL_LIMIT = 3.0


def fit_problems(info) -> list[str]:
    """Why a :func:`fit_coefficients` result should not be used (empty when it explains the logs).

    The residual is in units of each channel's noise level, so a model that
    explains the logs leaves an RMS near 1; well above :data:`RESIDUAL_LIMIT`
    the logged motion has a cause the fit does not have (most often a water
    current it was not told about, or a vehicle other than the one assumed).
    """
    problems = []
    rms = info["rms_scaled_residual"]
    if not rms <= RESIDUAL_LIMIT:
        problems.append(f"RMS scaled residual {rms:.3g} (1 = the logs' noise level, at most {RESIDUAL_LIMIT:g} "
                        f"accepted); try: the water current the logs were taken in (--current-mps, or logs that "
                        f"record it), --geometry if the jets may differ, a shorter --window-s, or logs of this "
                        f"vehicle's mass and inertia")
    return problems


def format_report(values, info) -> str:
    """A plain-text summary of a :func:`fit_coefficients` result (what the CLI prints)."""
    lines = [f"{info['windows']} windows of {info['window_s']:g} s ({info['samples']} samples), "
             f"{info['iterations']} iterations, cost {info['cost_history'][0]:.4g} -> {info['cost_history'][-1]:.4g}, "
             f"RMS scaled residual {info['rms_scaled_residual']:.3f} (1 = at the noise level)",
             f"{'key':8s} {'start':>12s} {'fitted':>12s} {'rel. s.e.':>9s}"]
    for k in info["fitted"]:
        lines.append(f"{k:8s} {info['start'][k]:12.5g} {values[k]:12.5g} {100 * info['relative_std_error'][k]:8.2f}%")
    corr = np.asarray(info["correlation"])
    keys = info["fitted"]
    pairs = [(abs(corr[i, j]), keys[i], keys[j]) for i in range(len(keys)) for j in range(i)]
    strong = [f"{a}/{b} {c:.2f}" for c, a, b in sorted(pairs, reverse=True) if c > 0.9]
    if strong:
        lines.append("strongly correlated (only their combination is well determined): " + ", ".join(strong[:6]))
    if info["undetermined"]:
        lines.append("not determined by these logs (held near the start by the prior; excite them or drop them): "
                     + ", ".join(info["undetermined"]))
    return "\n".join(lines)
