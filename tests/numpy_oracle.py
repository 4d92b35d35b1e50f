"""An independent plain-NumPy (float64) implementation of ``jaxauv.rollout``.

Written from the equations in the module docstrings, as a second
implementation to test the JAX closed loop against.  Only the *parameters*
are read out of the jaxauv ``Vehicle`` / ``Gains`` / ``Scenario`` modules (as
float64 NumPy arrays, once, before the loop); nothing inside the per-step loop
calls jaxauv or JAX.

Per control tick (period Ts = substeps * dt):

1. perfect measurement ``y = (u, y, z, theta, psi)``;
2. five discrete PIDs (parallel or ideal form, forward-Euler integrator and
   derivative filter, output clip to +-limit, clamping anti-windup, optional
   derivative on measurement, yaw error wrapped to (-pi, pi]); on the axes of
   ``derivative_from_rate`` the filter takes the true rate instead, rho = -y'
   (y' = (R nu_lin)_y, (R nu_lin)_z, theta' = q cos phi - r sin phi,
   psi' = (q sin phi + r cos phi) / cos theta), ``x_f += N Ts (rho - x_f)``
   and the D path is ``D x_f`` after that update (started at 0); with a hold
   mode, per axis a low-passed error ``e_f += b (e - e_f)``, b = Ts / (tau_e + Ts),
   counts the consecutive samples with ``|e_f| < band``; the axis holds from the
   sample that count reaches ``round(dwell / Ts)`` until one with ``|e_f| > release``,
   while holding its P term reads s e + (1 - s) e_f instead of e, its D term is
   multiplied by the gain scale s, and its command passes a low-pass of the hold
   time constant;
3. hard jet switching: per axis the sign of the command picks the + or - row
   of the switching table, rows add in Q^2 (thrust) weighted by c^2
   (``actuation="flow"``) or |c| (``actuation="thrust"``); mixer ``clip``
   saturates each pump, ``desaturate`` scales all demands so the busiest pump
   sits at Q_max;
4. ``substeps`` classical RK4 steps of the 19-dimensional plant state
   ``(eta, nu, delivered flows)`` with the commanded flows held:

       M nu_r' = tau - C(nu_r) nu_r - D(nu_r) nu_r - g(eta)
       nu'     = nu_r' - [omega x v_c ; 0]            (v_c = R^T V_c, body frame)
       eta'    = [R nu_lin ; T(phi, theta) omega]
       Q'      = (Q_cmd - Q) / tau_pump
       tau     = B (rho Q^2 / A) - [rho Q_7 u_r, 0, 0, 0, 0, 0]

The returned dict is sampled like ``jaxauv.Trajectory``: the plant state at
the start of each tick and the flows commanded at that tick.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["oracle_rollout", "OracleParams", "extract_params"]


def _f64(x) -> np.ndarray:
    return np.array(np.asarray(x), dtype=np.float64)


class OracleParams:
    """Every number the closed loop needs, as float64 NumPy values."""

    def __init__(self, vehicle, gains, scenario):
        h = vehicle.hydro
        # --- hull and hydrostatics
        m = float(_f64(vehicle.mass))
        g = float(_f64(vehicle.gravity))
        self.W = m * g
        self.B = float(_f64(vehicle.buoyancy_ratio)) * m * g
        self.bg = float(_f64(vehicle.bg))
        self.rho = float(_f64(vehicle.rho))
        ix, iy, iz = (float(v) for v in _f64(vehicle.inertia))
        x_udot, y_vdot, m_qdot = (float(_f64(v)) for v in (h.X_udot, h.Y_vdot, h.M_qdot))
        # M = M_RB + M_A, diagonal: Z_wdot = Y_vdot, N_rdot = M_qdot, K_pdot = 0
        self.m_diag = np.array([m - x_udot, m - y_vdot, m - y_vdot, ix, iy - m_qdot, iz - m_qdot])
        # --- damping
        self.X_uu, self.Y_vv, self.Z_ww = (float(_f64(v)) for v in (h.X_uu, h.Y_vv, h.Z_ww))
        self.K_p, self.M_qq, self.N_rr = (float(_f64(v)) for v in (h.K_p, h.M_qq, h.N_rr))
        self.use_drag_poly = bool(h.use_drag_poly)
        A1, A2, A3, B1, B2, C1, C2 = (float(v) for v in _f64(h.drag_poly))
        V = float(_f64(h.poly_speed))
        self.poly_A = A1 * V * V + A2 * V + A3
        self.poly_B = B1 * V + B2
        self.poly_C = C1 * V**C2
        self.ratio_max = math.tan(float(_f64(h.poly_alpha_max)))
        self.u_reg2 = float(_f64(h.poly_u_reg)) ** 2
        # --- jets: column i of B is [d_i ; r_i x d_i] with r_i = (x_i, 0, 0)
        d = _f64(vehicle.jets.directions)
        xs = _f64(vehicle.jets.stations) * float(_f64(vehicle.jets.lever))
        alloc = np.zeros((6, 7))
        for i in range(7):
            dx, dy, dz = d[i]
            alloc[:, i] = [dx, dy, dz, 0.0, -xs[i] * dz, xs[i] * dy]
        self.alloc = alloc
        self.inv_area = 1.0 / _f64(vehicle.jets.area)
        # --- pumps and the switching table
        self.q_max = float(_f64(vehicle.pumps.max_flow))
        self.tau_pump = float(_f64(vehicle.pumps.time_constant))
        self.table = _f64(vehicle.switching_table)
        # --- controller
        self.P, self.I, self.D, self.N = (_f64(getattr(gains, k)) for k in "PIDN")
        self.dt = float(_f64(scenario.dt))
        self.substeps = int(scenario.substeps)
        self.ticks = int(scenario.ticks)
        self.Ts = self.dt * self.substeps
        self.limit = np.broadcast_to(_f64(scenario.output_limit), (5,)).copy()
        self.logic = scenario.logic
        self.mixer = scenario.mixer
        self.actuation = scenario.actuation
        self.form = scenario.form
        self.anti_windup = bool(scenario.anti_windup)
        self.dom = bool(scenario.derivative_on_measurement)
        self.rate_axes = tuple(bool(x) for x in scenario.derivative_from_rate)
        # the command low-pass: None is no filter, tau = 0 passes the PID output through
        tau = scenario.command_filter
        self.tau = None if tau is None else np.broadcast_to(_f64(tau), (5,)).copy()
        h = scenario.hold
        self.hold = None if h is None else {k: np.broadcast_to(_f64(getattr(h, k)), (5,)).copy()
                                            for k in ("band", "release", "dwell_s", "tau", "gain_scale", "error_tau")}
        if self.logic != "hard":
            raise NotImplementedError("the oracle implements the hard switching logic only")
        if self.mixer not in ("clip", "desaturate") or self.actuation not in ("flow", "thrust"):
            raise ValueError(f"unknown mixer/actuation {self.mixer!r}/{self.actuation!r}")
        if self.form not in ("parallel", "ideal"):
            raise ValueError(f"unknown PID form {self.form!r}")
        # --- scenario
        sp = _f64(scenario.setpoint)
        self.setpoints = np.broadcast_to(sp, (self.ticks, 5)).copy()
        self.current = _f64(scenario.current)
        self.eta0 = _f64(scenario.eta0)
        self.nu0 = _f64(scenario.nu0)


extract_params = OracleParams


# ----------------------------------------------------------------------------- plant

def _rot(phi, theta, psi):
    """Body-to-earth rotation Rz(psi) Ry(theta) Rx(phi), as an explicit product."""
    c, s = math.cos, math.sin
    rx = np.array([[1.0, 0.0, 0.0], [0.0, c(phi), -s(phi)], [0.0, s(phi), c(phi)]])
    ry = np.array([[c(theta), 0.0, s(theta)], [0.0, 1.0, 0.0], [-s(theta), 0.0, c(theta)]])
    rz = np.array([[c(psi), -s(psi), 0.0], [s(psi), c(psi), 0.0], [0.0, 0.0, 1.0]])
    return rz @ ry @ rx


def _cross(a, b):
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _shape(p: OracleParams, a, b):
    """C_D(|w/u|)/C_D(0), Eqs. (11)-(16), with w/u regularised as a b / (a^2 + u_reg^2), clamped to tan(15 deg)."""
    ratio = a * b / (a * a + p.u_reg2)
    ratio = min(max(ratio, -p.ratio_max), p.ratio_max)
    return (p.poly_A * ratio * ratio + p.poly_B * abs(ratio) + p.poly_C) / p.poly_C


def _deriv(p: OracleParams, s, q_cmd):
    """ds/dt for s = [eta(6), nu(6), Q(7)]."""
    eta, nu, q = s[0:6], s[6:12], s[12:19]
    phi, theta, psi = eta[3], eta[4], eta[5]
    R = _rot(phi, theta, psi)
    omega = nu[3:6]
    # current in the body frame, relative velocity
    vc = R.T @ p.current
    nur = nu.copy()
    nur[0:3] -= vc
    u, v, w, pr, qr, rr = nur
    # jet wrench
    tau = p.alloc @ (p.rho * q * q * p.inv_area)
    tau[0] -= p.rho * q[6] * u
    # Coriolis + centripetal (rigid body and added mass), Kirchhoff form
    lin = p.m_diag[0:3] * nur[0:3]
    ang = p.m_diag[3:6] * nur[3:6]
    wr = nur[3:6]
    cor = np.concatenate([_cross(wr, lin), _cross(nur[0:3], lin) + _cross(wr, ang)])
    # damping D(nu_r) nu_r (coefficients carry SNAME signs <= 0)
    if p.use_drag_poly:
        fp, fy = _shape(p, u, w), _shape(p, u, v)
    else:
        fp = fy = 1.0
    damp = -np.array([p.X_uu * u * abs(u), p.Y_vv * v * abs(v), p.Z_ww * w * abs(w),
                      p.K_p * pr, p.M_qq * fp * qr * abs(qr), p.N_rr * fy * rr * abs(rr)])
    # restoring forces: CG at the origin, CB at (0, 0, -BG)
    cph, sph, cth, sth = math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta)
    wb = p.W - p.B
    rest = np.array([wb * sth, -wb * cth * sph, -wb * cth * cph,
                     p.bg * p.B * cth * sph, p.bg * p.B * sth, 0.0])
    nur_dot = (tau - cor - damp - rest) / p.m_diag
    nu_dot = nur_dot.copy()
    nu_dot[0:3] -= _cross(omega, vc)  # d/dt (R^T V_c) = -omega x v_c
    # kinematics
    pos_dot = R @ nu[0:3]
    pw, qw, rw = omega
    tth = math.tan(theta)
    att_dot = np.array([pw + (qw * sph + rw * cph) * tth, qw * cph - rw * sph, (qw * sph + rw * cph) / cth])
    q_dot = (q_cmd - q) / p.tau_pump
    return np.concatenate([pos_dot, att_dot, nu_dot, q_dot])


def _rk4(p: OracleParams, s, q_cmd):
    h = p.dt
    k1 = _deriv(p, s, q_cmd)
    k2 = _deriv(p, s + 0.5 * h * k1, q_cmd)
    k3 = _deriv(p, s + 0.5 * h * k2, q_cmd)
    k4 = _deriv(p, s + h * k3, q_cmd)
    return s + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


# ----------------------------------------------------------------------------- controller

def _true_rate(s):
    """(5,) time derivative of the perfect measurement at plant state ``s`` (surge: NaN, unused)."""
    phi, theta, psi = s[3:6]
    v_earth = _rot(phi, theta, psi) @ s[6:9]
    q, r = s[10], s[11]
    return np.array([math.nan, v_earth[1], v_earth[2], q * math.cos(phi) - r * math.sin(phi),
                     (q * math.sin(phi) + r * math.cos(phi)) / math.cos(theta)])


def _hold_mode(p: OracleParams, hold, e):
    """The hold mode's sample (perfect sensing: every error finite): updates ``hold`` = [e_f, count, mode,
    entered] (lists of five) in place and returns the five modes."""
    h = p.hold
    for a in range(5):
        b = p.Ts / (h["error_tau"][a] + p.Ts)
        hold[0][a] = hold[0][a] + b * (e[a] - hold[0][a])
        dwell = max(round(h["dwell_s"][a] / p.Ts), 1)
        hold[1][a] = min(hold[1][a] + 1, dwell) if abs(hold[0][a]) < h["band"][a] else 0
        before = hold[2][a]
        if hold[2][a]:
            hold[2][a] = abs(hold[0][a]) <= h["release"][a]
        else:
            hold[2][a] = hold[1][a] >= dwell
        hold[3][a] = hold[2][a] and not before
    return list(hold[2])


def _controller(p: OracleParams, xi, xf, c_prev, setpoint, meas, rate=None, hold=None):
    """One sample; returns (xi, xf, command u, pump flows, desaturation peak, fault).

    ``c_prev`` is the last command, the state of the optional first-order
    low-pass c = a u + (1 - a) c_prev, a = Ts / (tau + Ts), on each PID output.
    ``hold`` is the hold mode's state (:func:`_hold_mode`), None without one.
    """
    e = setpoint - meas
    e[4] = math.atan2(math.sin(e[4]), math.cos(e[4]))
    finite = np.isfinite(e)
    e = np.where(finite, e, 0.0)
    modes = [False] * 5 if hold is None else _hold_mode(p, hold, e)
    d_in = np.where(finite, -meas, 0.0) if p.dom else e
    xi_new = xi.copy()
    xf_new = xf.copy()
    u = np.zeros(5)
    for a in range(5):
        from_rate = p.rate_axes[a]
        diff = (-rate[a] if from_rate else d_in[a]) - xf[a]
        if a == 4 and not from_rate:  # yaw: the derivative path sees the wrapped difference
            diff = math.atan2(math.sin(diff), math.cos(diff))
        dpath = p.D[a] * (xf[a] + p.N[a] * p.Ts * diff) if from_rate else p.D[a] * p.N[a] * diff
        g = p.hold["gain_scale"][a] if modes[a] else 1.0
        ep = g * e[a] + (1.0 - g) * hold[0][a] if modes[a] else e[a]
        dpath = g * dpath
        if p.form == "parallel":
            raw = p.P[a] * ep + xi[a] + dpath
        else:
            raw = p.P[a] * (ep + xi[a] + dpath)
        lim = p.limit[a]
        u[a] = lim if raw > lim else (-lim if raw < -lim else raw)
        inc = p.I[a] * p.Ts * e[a]
        if p.anti_windup and abs(raw) > lim:
            push = inc * p.P[a] if p.form == "ideal" else inc
            if np.sign(push) == np.sign(raw):
                inc = 0.0
        xi_new[a] = xi[a] + inc
        xf_new[a] = xf[a] + p.N[a] * p.Ts * diff
        if a == 4 and not from_rate:
            xf_new[a] = math.atan2(math.sin(xf_new[a]), math.cos(xf_new[a]))
        tau = p.hold["tau"][a] if modes[a] else (None if p.tau is None else p.tau[a])
        if tau is None and p.hold is not None:
            tau = 0.0
        if tau is not None:
            alpha = p.Ts / (tau + p.Ts)
            u[a] = alpha * u[a] + (1.0 - alpha) * c_prev[a]
    # switching logic, summed in thrust (Q^2) space
    q2 = np.zeros(7)
    for a in range(5):
        row = p.table[2 * a] if u[a] > 0.0 else p.table[2 * a + 1]
        weight = u[a] * u[a] if p.actuation == "flow" else abs(u[a])
        q2 += weight * p.q_max**2 * row * row
    peak = 1.0
    if p.mixer == "desaturate":
        peak = max(1.0, float(np.max(q2)) / p.q_max**2)
        q2 = q2 / peak
    flows = np.sqrt(np.maximum(q2, 0.0))
    flows = np.minimum(np.maximum(flows, 0.0), p.q_max)
    ok = np.isfinite(flows)
    flows = np.where(ok, flows, 0.0)
    fault = int((not finite.all()) or (not ok.all()))
    return xi_new, xf_new, u, flows, peak, fault


# ----------------------------------------------------------------------------- rollout

def oracle_rollout(vehicle, gains, scenario) -> dict:
    """Closed loop in plain NumPy float64, sampled like ``jaxauv.Trajectory``.

    Returns a dict with ``t`` (N,), ``eta`` (N, 6), ``nu`` (N, 6), ``flows``
    (N, 7, commanded at the tick), ``pump_flows`` (N, 7, delivered at the start
    of the tick), ``measurement`` (N, 5), ``command`` (N, 5), ``desat_peak``
    (N,, the desaturation divisor, 1 when inactive), ``hold`` (N, 5, the hold mode of each sample; all
    false without one) and ``faults``.
    """
    p = OracleParams(vehicle, gains, scenario)
    n = p.ticks
    out = {k: np.zeros((n, w)) for k, w in (("eta", 6), ("nu", 6), ("flows", 7), ("pump_flows", 7),
                                            ("measurement", 5), ("command", 5))}
    out["desat_peak"] = np.ones(n)
    s = np.concatenate([p.eta0, p.nu0, np.zeros(7)])
    xi = np.zeros(5)
    meas0 = np.array([s[6], s[1], s[2], s[4], s[5]])
    xf = -meas0 if p.dom else np.zeros(5)  # bumpless start of the derivative on measurement
    xf = np.where(p.rate_axes, 0.0, xf)  # a filtered rate starts at rest
    faults = 0
    u = np.zeros(5)
    hold = None if p.hold is None else [[0.0] * 5, [0] * 5, [False] * 5, [False] * 5]
    out["hold"] = np.zeros((n, 5), bool)
    for k in range(n):
        meas = np.array([s[6], s[1], s[2], s[4], s[5]])
        xi, xf, u, flows, peak, fault = _controller(p, xi, xf, u, p.setpoints[k], meas, _true_rate(s), hold)
        if hold is not None:
            out["hold"][k] = hold[2]
        faults += fault
        out["eta"][k] = s[0:6]
        out["nu"][k] = s[6:12]
        out["pump_flows"][k] = s[12:19]
        out["measurement"][k] = meas
        out["command"][k] = u
        out["flows"][k] = flows
        out["desat_peak"][k] = peak
        for _ in range(p.substeps):
            s = _rk4(p, s, flows)
    out["t"] = np.arange(n) * p.Ts
    out["faults"] = faults
    return out
