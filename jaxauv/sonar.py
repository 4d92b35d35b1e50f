"""Sonar ranges to a circular pipe wall and their triangulation, paper Section IV, Eqs. (18)-(25).

Frames are Fossen's: earth NED with the pipe axis along earth x through
y = z = 0, body x forward, y starboard, z down.  A beam at angle ``a`` lies in
the body (y, z) cross-section and points along ``(0, cos a, -sin a)``, so 90 deg
is straight up; the paper's Da, Db, Dc are the beams at 90, 225 and 315 deg.

:func:`wall_distances` is the forward model (a ray cast per beam),
:func:`triangulate` the estimator that inverts it: the circumcentre of the
three wall points for three beams, a known-radius circle fit for more.  Both
are pure, keep values and gradients finite everywhere, and work under
``jit``, ``vmap`` and ``grad`` in float32 and float64.  Noise, dropouts and
spikes belong to the sensor model that calls the ray cast, not here.
"""

from __future__ import annotations

import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._util import as_float, check_field, safe_norm, safe_sqrt, sincos
from .dynamics import _body_to_earth, _trig
from .wall import Wall, make_wall


class Pipe(eqx.Module):
    """A straight circular pipe whose axis is the earth x axis through y = z = 0."""

    diameter: jax.Array
    """Inner diameter D [m] (0.8 in the built-in scenarios)."""
    wall: Wall | None = eqx.field(default_factory=make_wall)
    """Contact parameters of its wall (:mod:`jaxauv.wall`); None is no wall (open water, the hull passes through)."""

    def __check_init__(self):
        check_field("pipe.diameter (diameter_m)", self.diameter, unit="m", positive=True)

    @property
    def radius(self):
        """R = 0.5 D [m], the paper's first parameter of Section IV."""
        return 0.5 * self.diameter


def make_pipe(diameter=0.4, wall: Wall | None = None) -> Pipe:
    """A :class:`Pipe` of the given inner diameter [m], its wall :func:`jaxauv.wall.make_wall`'s unless given."""
    return Pipe(diameter=as_float(diameter), wall=make_wall() if wall is None else wall)


class SonarArray(eqx.Module):
    """B range finders looking out at the pipe wall from the hull."""

    angles: jax.Array
    """(B,) nominal beam angles in the body (y, z) plane [rad]; direction (0, cos a, -sin a), 90 deg is up."""
    mounts: jax.Array
    """(B, 3) mounting points in the body frame [m], relative to the centre of gravity."""
    angle_errors: jax.Array
    """(B,) mounting angle errors [rad], added to ``angles`` by the ray cast only (the estimator does not know them)."""
    max_range: jax.Array
    """Longest range a sonar reports [m]; a beam that would see no wall within it reads this."""
    min_range: jax.Array
    """Shortest range a sonar can measure (its blind zone) [m]."""

    def __check_init__(self):
        b = self.angles.shape[-1:]
        if self.mounts.shape[-2:] != b + (3,) or self.angle_errors.shape[-1:] != b:
            raise ValueError(f"sonars: angles {self.angles.shape}, mounts {self.mounts.shape} and "
                             f"angle_errors {self.angle_errors.shape} must be (B,), (B, 3), (B,)")
        check_field("sonars.angles (angles_deg)", self.angles, unit="rad")
        check_field("sonars.mounts (mounts_m)", self.mounts, unit="m")
        check_field("sonars.angle_errors", self.angle_errors, unit="rad")
        check_field("sonars.min_range (min_range_m)", self.min_range, unit="m", nonnegative=True)
        check_field("sonars.max_range (max_range_m)", self.max_range, unit="m", positive=True)
        check_field("sonars.max_range - min_range", self.max_range - self.min_range, unit="m", positive=True)


def beam_directions(angles):
    """(..., 2) unit beam directions (y, z) = (cos a, -sin a) in the body cross-section."""
    s, c = sincos(angles)
    return jnp.stack([c, -s], axis=-1)


def paper_sonars(hull_radius=0.05, *, angles_deg=(90.0, 225.0, 315.0), x=0.0, angle_errors=None,
                 max_range=2.0, min_range=0.01) -> SonarArray:
    """The paper's three beams (Da up, Db and Dc 45 deg below horizontal), mounted on the hull.

    Each sonar sits on the hull surface at ``hull_radius`` [m] along its own
    nominal beam, at body station ``x`` [m] (0 amidships; a fore or aft array
    is the same call with x != 0).  ``angle_errors`` [rad] default to zero.
    The ranges [m] are assumptions (the paper does not print them): a short
    blind zone, since the wall is only ~0.15 m away in a 0.4 m pipe.
    """
    angles = np.deg2rad(np.asarray(angles_deg, np.float64))
    mounts = np.stack([np.full_like(angles, x), hull_radius * np.cos(angles), -hull_radius * np.sin(angles)], -1)
    errors = np.zeros_like(angles) if angle_errors is None else np.broadcast_to(angle_errors, angles.shape)
    return SonarArray(angles=as_float(angles), mounts=as_float(mounts), angle_errors=as_float(errors),
                      max_range=as_float(max_range), min_range=as_float(min_range))


# a beam this close to the pipe axis (sin^2 of its angle to it) never meets the wall
_PARALLEL_SIN2 = 1e-12


def wall_distances(pipe: Pipe, sonars: SonarArray, eta) -> jax.Array:
    """(B,) range [m] from each mount to the wall along its beam, the forward model of Section IV.

    Mount point p and beam direction d (nominal angle plus mounting error) are
    rotated by R = Rz(psi) Ry(theta) Rx(phi) and p is shifted by the vehicle
    position, so eta[1:3] is the offset from the pipe centre.  The wall is
    y^2 + z^2 = R^2; with a = dy^2 + dz^2, h = py dy + pz dz, c = py^2 + pz^2 - R^2
    the ray meets it at t = (-h + sqrt(h^2 - a c)) / a, the positive root for a
    mount inside the pipe (c < 0).  It is evaluated as -c / (h + sqrt(.)) when
    h >= 0 so neither form subtracts nearly equal numbers.  A beam (nearly)
    along the axis, or one that never meets the wall, reads ``max_range``, and
    so does any longer range: the result is continuous in eta.  Mounts are
    assumed inside the pipe; one outside it (hull through the wall, see
    :func:`wall_clearance`) gives no meaningful range.
    """
    eta = jnp.asarray(eta)
    # rotations written out per component: under vmap a (3, 3) matmul per scenario becomes a
    # loop of tiny GEMMs on the CPU, while this stays elementwise
    c = _trig(eta[3], eta[4], eta[5])
    dir_yz = beam_directions(sonars.angles + sonars.angle_errors)
    m = sonars.mounts
    _, py, pz = _body_to_earth(c, m[:, 0], m[:, 1], m[:, 2])
    py, pz = py + eta[1], pz + eta[2]
    _, dy, dz = _body_to_earth(c, 0.0, dir_yz[:, 0], dir_yz[:, 1])
    return beam_range(py, pz, dy, dz, pipe.radius**2, sonars.max_range)


def beam_range(py, pz, dy, dz, radius2, max_range):
    """Range [m] along the beam from the earth-frame mount offset (py, pz) from the pipe axis, in
    direction (dy, dz), to the wall y^2 + z^2 = radius2, capped at ``max_range``; elementwise, so the
    batched sensor chain calls it on one beam's scalars (see :func:`wall_distances`)."""
    a = dy * dy + dz * dz
    h = py * dy + pz * dz
    c = py * py + pz * pz - radius2
    disc = h * h - a * c
    s = safe_sqrt(disc)
    hit = (a > _PARALLEL_SIN2) & (disc >= 0)
    near = h < 0
    a_safe = jnp.where(hit, a, 1.0)
    den = jnp.where(near | ~hit, 1.0, h + s)
    den = jnp.where(den == 0, 1.0, den)  # mount on the wall, beam tangent: t = 0 either way
    t = jnp.where(near, (s - h) / a_safe, -c / den)
    t = jnp.where(hit & (t >= 0), t, max_range)
    return jnp.minimum(t, max_range)


def wall_clearance(pipe: Pipe, hull_radius, eta, length=1.15):
    """Smallest gap [m] between hull surface and pipe wall; negative means contact.

    Approximated as R - hull_radius - the largest distance of the hull centre
    line from the pipe axis.  That distance is convex along the centre line, so
    its largest value is at one of the ends, the nose and tail points at body
    x = +-length/2 [m] rotated by the attitude.  The tilted hull's own
    cross-section and the tapered nose and tail are ignored (conservative).
    """
    eta = jnp.asarray(eta)
    _, ay, az = _body_to_earth(_trig(eta[3], eta[4], eta[5]), 1.0, 0.0, 0.0)  # hull axis, earth frame
    half = 0.5 * length
    nose = safe_norm(jnp.stack([eta[1] + half * ay, eta[2] + half * az]))
    tail = safe_norm(jnp.stack([eta[1] - half * ay, eta[2] - half * az]))
    return pipe.radius - hull_radius - jnp.maximum(nose, tail)


def _cross2(u, v):
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def _triangle_quality(p):
    """4 sqrt(3) area / (sum of squared sides) of (..., 3, 2) triangles: 1 equilateral, 0 collinear."""
    b, c = p[..., 1, :] - p[..., 0, :], p[..., 2, :] - p[..., 0, :]
    d = c - b
    # sums of two written out: a reduction over a size-2 axis is a loop of its own on XLA:CPU
    sides2 = (b[..., 0] ** 2 + b[..., 1] ** 2) + (c[..., 0] ** 2 + c[..., 1] ** 2) + (d[..., 0] ** 2 + d[..., 1] ** 2)
    return 2.0 * np.sqrt(3.0) * jnp.abs(_cross2(b, c)) / jnp.where(sides2 > 0, sides2, 1.0)


def _circumcentre(p):
    """Centre of the circle through three points (3, 2), Eqs. (18)-(25) in closed form.

    Eqs. (18)-(19): chords b = P2 - P1, c = P3 - P1.  Eqs. (20)-(23): the
    bisector of b leaves its midpoint along n = (-b_z, b_y) (b x the out-of-page
    axis, not normalised), so the centre is P1 + b/2 + L1 n.  Eq. (24) asks that
    point to lie on the bisector of c too, (C - P1) . c = |c|^2 / 2, which gives
    L1 = c . (c - b) / (2 b x c) without a solver; Eq. (25) is then C itself.
    """
    b, c = p[1] - p[0], p[2] - p[0]
    n = jnp.stack([-b[1], b[0]])
    # c . (c - b) written out: under vmap jnp.dot is a batched dot, a loop of tiny GEMMs on XLA:CPU
    l1 = (c[0] * (c[0] - b[0]) + c[1] * (c[1] - b[1])) / (2.0 * _cross2(b, c))
    return p[0] + 0.5 * b + l1 * n


def _inv2_apply(m, v):
    """m^-1 v for a symmetric 2x2 m, 0 where m is singular (finite gradient)."""
    det = m[0, 0] * m[1, 1] - m[0, 1] * m[1, 0]
    info = jnp.finfo(m.dtype)
    ok = jnp.abs(det) > info.eps * (m[0, 0] * m[1, 1] + m[0, 1] ** 2) + info.tiny
    det = jnp.where(ok, det, 1.0)
    out = jnp.stack([m[1, 1] * v[0] - m[0, 1] * v[1], m[0, 0] * v[1] - m[1, 0] * v[0]]) / det
    return jnp.where(ok, out, 0.0)


def _circle_fit(p, radius, iterations):
    """Centre of the circle of known radius closest to (B, 2) points: min sum (|P_i - C| - R)^2.

    Started from the algebraic (Kasa) fit, min sum (|P_i|^2 - 2 P_i . C - k)^2,
    which is linear in (C, k); about the centroid it decouples to
    S c = sum Q_i |Q_i|^2 / 2 with S = sum Q_i Q_i^T, so it needs no solver and
    is exact for points on a circle.  Then Gauss-Newton on the geometric
    residuals r_i = |P_i - C| - R with J_i = -e_i (e_i the unit vector from C):
    (sum e_i e_i^T) dC = sum e_i r_i, in a fixed number of steps.
    """
    mean = jnp.mean(p, axis=0)
    q = p - mean
    s = q.T @ q
    centre = mean + _inv2_apply(s, 0.5 * (q.T @ jnp.sum(q * q, -1)))

    def step(_, centre):
        u = p - centre
        dist = safe_norm(u, axis=-1)
        e = u / jnp.where(dist > 0, dist, 1.0)[:, None]
        return centre + _inv2_apply(e.T @ e, e.T @ (dist - radius))

    return jax.lax.fori_loop(0, iterations, step, centre)


def triangulate(ranges, beam_angles_rad, mount_offsets=None, *, pipe_radius=None, previous=None,
                valid_mask=None, min_range=0.0, max_range=jnp.inf, min_quality=0.02, radius_tol=None,
                iterations=8, attitude=None):
    """Vehicle offset (y_m, z_m) [m] from the pipe centre, from B >= 3 wall ranges; Eqs. (18)-(25).

    The wall points in the body (y, z) plane are P_i = m_i + r_i (cos a_i, -sin a_i),
    with ``mount_offsets`` m_i ((B, 2) as (y, z), or (B, 3) body mounts whose
    y, z are used; zero by default, i.e. ranges measured from the centre line).
    The pipe centre C is the circumcentre of the three points for B = 3
    (Eqs. (18)-(25) in closed form, ``pipe_radius`` not needed) and the
    known-radius least-squares circle for B > 3 (``pipe_radius`` required,
    ``iterations`` Gauss-Newton steps from the Kasa fit; each cuts the
    stationarity residual ~10-20x at centimetre noise, so 8 reach float64
    rounding for the paper's error levels).  The offset is -C:
    body-aligned, z down, with roll not removed (rotate by the IMU roll for
    earth axes).

    The estimate is flagged invalid, and ``previous`` (zeros if None) returned
    in its place, when any range is non-finite, outside [min_range, max_range]
    [m] or masked out by ``valid_mask``; when every triple of wall points is
    nearly collinear (largest 4 sqrt(3) area / sum of squared sides below
    ``min_quality``); and, if ``radius_tol`` [m] and ``pipe_radius`` are both
    given, when a wall point is further than radius_tol from the fitted wall.
    Invalid inputs are replaced by a well-conditioned reference geometry
    before any division (the double-where trick), so the output and its
    gradient w.r.t. the ranges are always finite, and zero where invalid.

    With ``attitude`` (roll, pitch, yaw) [rad] the wall points are rotated into
    earth axes before the fit (with the mounts' body x when (B, 3) mounts are
    given).  The wall is a cylinder along earth x, so its points' earth (y, z)
    lie on the pipe circle whatever the attitude: the offset is then exact in
    earth axes for a tilted vehicle, where the body-plane fit is biased (the
    beams cross the pipe obliquely).

    Returns ``(offset (2,), valid bool)``.  Written for one reading; ``vmap`` for batches.
    """
    ranges = jnp.asarray(ranges)
    if not jnp.issubdtype(ranges.dtype, jnp.floating):
        ranges = as_float(ranges)
    dtype = ranges.dtype
    n = ranges.shape[-1]
    if ranges.ndim != 1 or n < 3:
        raise ValueError(f"triangulate needs (B,) ranges with B >= 3, got shape {ranges.shape}")
    if n > 3 and pipe_radius is None:
        raise ValueError(f"triangulate with B = {n} > 3 beams fits a circle of known radius: pass pipe_radius [m]")
    angles = jnp.broadcast_to(jnp.asarray(beam_angles_rad, dtype), (n,))
    mount_x = jnp.zeros(n, dtype)
    if mount_offsets is None:
        mounts = jnp.zeros((n, 2), dtype)
    else:
        mounts = jnp.asarray(mount_offsets, dtype)
        if mounts.shape not in ((n, 2), (n, 3)):
            raise ValueError(f"mount_offsets must be ({n}, 2) or ({n}, 3) [m], got {mounts.shape}")
        if mounts.shape[1] == 3:
            mount_x = mounts[:, 0]
        mounts = mounts[:, -2:]
    previous = jnp.zeros(2, dtype) if previous is None else jnp.asarray(previous, dtype)

    beam_ok = jnp.isfinite(ranges) & (ranges >= min_range) & (ranges <= max_range)
    if valid_mask is not None:
        beam_ok = beam_ok & jnp.asarray(valid_mask, bool)
    r = jnp.where(beam_ok, ranges, 1.0)  # first where: no NaN/inf reaches the geometry
    points = mounts + r[:, None] * beam_directions(angles)
    if attitude is not None:
        att = jnp.asarray(attitude, dtype)
        _, ey, ez = _body_to_earth(_trig(att[0], att[1], att[2]), mount_x, points[:, 0], points[:, 1])
        points = jnp.stack([ey, ez], axis=-1)

    if n == 3:  # one triangle: no gather (a batched gather is slow on XLA:CPU)
        quality = _triangle_quality(points)
    else:
        triples = np.array(list(itertools.combinations(range(n), 3)))
        quality = jnp.max(_triangle_quality(points[triples]))
    valid = jnp.all(beam_ok) & (quality >= min_quality)

    # second where: an invalid reading is swapped for points on a centred circle before any division
    ref_radius = 1.0 if pipe_radius is None else pipe_radius
    ref_angles = jnp.asarray(2.0 * np.pi * np.arange(n) / n, dtype)
    reference = ref_radius * beam_directions(ref_angles)
    safe_points = jnp.where(valid, points, reference)
    if n == 3:
        centre = _circumcentre(safe_points)
    else:
        centre = _circle_fit(safe_points, pipe_radius, iterations)

    if radius_tol is not None and pipe_radius is not None:
        misfit = jnp.abs(safe_norm(safe_points - centre, axis=-1) - pipe_radius)
        valid = valid & jnp.all(misfit <= radius_tol)
    return jnp.where(valid, -centre, previous), valid
