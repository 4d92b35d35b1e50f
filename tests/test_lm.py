"""The Levenberg-Marquardt solver on problems with known minima (numpy only, no rollouts)."""

import numpy as np
import pytest

from jaxauv.lm import LMOptions, levenberg_marquardt, lm_step


def _rosenbrock():
    # r = (10 (x2 - x1^2), 1 - x1): |r|^2 is Rosenbrock's function, minimum 0 at (1, 1)
    def r(x):
        return np.array([10.0 * (x[1] - x[0] ** 2), 1.0 - x[0]])

    def rj(x):
        return r(x), np.array([[-20.0 * x[0], 10.0], [-1.0, 0.0]])
    return r, rj


def test_rosenbrock_from_the_classic_start():
    r, rj = _rosenbrock()
    res = levenberg_marquardt(rj, r, [-1.2, 1.0], max_iterations=200, options=LMOptions(max_step=10.0))
    np.testing.assert_allclose(res.x, [1.0, 1.0], atol=1e-6)
    assert res.cost < 1e-12
    # Gauss-Newton in the valley: far fewer steps than a first-order method needs (thousands)
    assert res.steps < 40
    # the sum of squares of the kept point never rises
    kept = [h["cost"] for h in res.history if h["accepted"]]
    assert all(b < a for a, b in zip(kept, kept[1:]))


def test_linear_least_squares_matches_numpy_lstsq():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(40, 6)) * np.array([1.0, 10.0, 0.1, 3.0, 1.0, 100.0])  # badly scaled columns
    b = rng.normal(size=40)
    x_ref = np.linalg.lstsq(A, b, rcond=None)[0]
    res = levenberg_marquardt(lambda x: (A @ x - b, A), lambda x: A @ x - b, np.zeros(6), max_iterations=100,
                              options=LMOptions(max_step=1e3, ftol=1e-14))
    np.testing.assert_allclose(res.x, x_ref, rtol=1e-7, atol=1e-9)
    assert res.cost == pytest.approx(float(np.sum((A @ x_ref - b) ** 2)), rel=1e-10)


def test_step_limits_to_gauss_newton_and_to_scaled_gradient():
    rng = np.random.default_rng(0)
    J, r = rng.normal(size=(10, 3)), rng.normal(size=10)
    gn = -np.linalg.solve(J.T @ J, J.T @ r)
    np.testing.assert_allclose(lm_step(J, r, 1e-12), gn, rtol=1e-8)
    # heavy damping: the step turns toward -D^{-1} J^T r / lam (Marquardt's scaled gradient)
    lam = 1e8
    np.testing.assert_allclose(lm_step(J, r, lam), -(J.T @ r) / np.diag(J.T @ J) / lam, rtol=1e-6)
    clipped = lm_step(J, r, 1e-12, max_step=0.01)
    np.testing.assert_allclose(clipped, np.clip(gn, -0.01, 0.01))  # per entry, not scaled as a whole


def test_non_finite_trials_are_rejected_and_never_kept():
    # minimum at x = 3 but the residual is NaN beyond 1.5: the solver must stop at the boundary side
    def r(x):
        return np.array([np.nan if x[0] > 1.5 else x[0] - 3.0])

    res = levenberg_marquardt(lambda x: (r(x), np.ones((1, 1))), r, [0.0], max_iterations=50,
                              options=LMOptions(max_step=10.0))
    assert any(not h["accepted"] for h in res.history)
    assert np.isfinite(res.cost) and res.x[0] <= 1.5 and res.x[0] > 1.0
    with pytest.raises(ValueError, match="not finite"):
        levenberg_marquardt(lambda x: (r(x), np.ones((1, 1))), r, [2.0])


def test_callback_ends_the_run():
    r, rj = _rosenbrock()
    seen = []
    res = levenberg_marquardt(rj, r, [-1.2, 1.0], max_iterations=200,
                              callback=lambda k, x, c: seen.append(k) or k == 3)
    assert seen == [0, 1, 2, 3] and res.stopped == "callback" and res.steps == 3


def _stale_after_first(rj):
    # a Jacobian that is never recomputed: what Broyden updates alone would have to work with
    first = {}

    def f(x):
        r, J = rj(x)
        first.setdefault("J", J)
        return r, first["J"]
    return f


def test_broyden_halves_the_jacobians_and_its_fallback_is_what_converges():
    r, rj = _rosenbrock()
    opts = dict(max_iterations=200)
    exact = levenberg_marquardt(rj, r, [-1.2, 1.0], options=LMOptions(max_step=10.0, broyden=False), **opts)
    calls = {"n": 0}

    def counted(x):
        calls["n"] += 1
        return rj(x)
    res = levenberg_marquardt(counted, r, [-1.2, 1.0], options=LMOptions(max_step=10.0), **opts)
    np.testing.assert_allclose(res.x, [1.0, 1.0], atol=1e-6)
    assert res.iterations == calls["n"]  # Jacobians are counted as computed
    assert res.broyden_updates > 0 and res.iterations <= exact.iterations // 2
    # the fallback ran: some trial on an updated Jacobian was rejected and the true one computed there
    assert any(h["broyden"] and not h["accepted"] for h in res.history)
    # without recomputation (the start's Jacobian plus updates) it stalls in the valley
    alone = levenberg_marquardt(_stale_after_first(rj), r, [-1.2, 1.0], options=LMOptions(max_step=10.0), **opts)
    assert alone.cost > 1e-3


def test_broyden_on_a_linear_problem_keeps_the_exact_jacobian():
    # the secant update of an exact linear Jacobian is zero: lstsq's answer, few Jacobians
    rng = np.random.default_rng(5)
    A = rng.normal(size=(30, 4)) * np.array([1.0, 30.0, 0.1, 3.0])
    b = rng.normal(size=30)
    x_ref = np.linalg.lstsq(A, b, rcond=None)[0]
    res = levenberg_marquardt(lambda x: (A @ x - b, A), lambda x: A @ x - b, np.zeros(4), max_iterations=100,
                              options=LMOptions(max_step=1e3, ftol=1e-14, max_broyden=1000))
    np.testing.assert_allclose(res.x, x_ref, rtol=1e-7, atol=1e-9)
    assert res.iterations <= 3 and res.broyden_updates >= res.steps - 3


def test_options_are_validated():
    with pytest.raises(ValueError, match="max_broyden"):
        LMOptions(max_broyden=-1)


def test_ratio_damping_follows_nielsens_rule():
    # after each accepted step lam is scaled by max(1/3, 1 - (2 rho - 1)^3), rho = actual / predicted drop
    r, rj = _rosenbrock()
    res = levenberg_marquardt(rj, r, [-1.2, 1.0], max_iterations=200,
                              options=LMOptions(max_step=10.0, ratio_damping=True, broyden=False))
    np.testing.assert_allclose(res.x, [1.0, 1.0], atol=1e-6)
    h = res.history
    pairs = [(a, b) for a, b in zip(h, h[1:]) if a["accepted"]]
    assert len(pairs) > 5
    for a, b in pairs:
        rho = min(a["ratio"], 1.0)
        assert b["damping"] == pytest.approx(max(a["damping"] * max(1 / 3, 1 - (2 * rho - 1) ** 3), 1e-12))
    # the rule is not the fixed shrink: some accepted step was predicted poorly enough to keep or raise lam
    assert any(b["damping"] > a["damping"] / 3 * 1.01 for a, b in pairs)


def _linear(seed=5):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(30, 4)) * np.array([1.0, 30.0, 0.1, 3.0])
    return A, rng.normal(size=30)


def test_gtol_on_an_updated_jacobian_refreshes_and_times_the_refresh(monkeypatch):
    # a fake clock: a Jacobian costs 1 s, a trial 0.01 s; the last entry must carry the refresh's time
    clock, jac_done = {"t": 100.0}, []
    monkeypatch.setattr("jaxauv.lm.time.perf_counter", lambda: clock["t"])
    A, b = _linear()

    def rj(x):
        clock["t"] += 1.0
        jac_done.append(clock["t"])
        return A @ x - b, A

    def r(x):
        clock["t"] += 0.01
        return A @ x - b
    res = levenberg_marquardt(rj, r, np.zeros(4), max_iterations=100,
                              options=LMOptions(max_step=1e3, ftol=0.0, gtol=1e-6, max_broyden=1000))
    # the small gradient was first seen on the updated Jacobian, re-judged on the true one (the second)
    assert res.stopped == "gtol" and res.iterations == 2 == len(jac_done) and res.history[-1]["broyden"]
    assert res.history[-1]["seconds"] == pytest.approx(jac_done[-1] - 100.0)
    np.testing.assert_allclose(res.x, np.linalg.lstsq(A, b, rcond=None)[0], rtol=1e-5)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_a_non_finite_refreshed_jacobian_stops_at_the_last_finite_point(bad):
    A, b = _linear()
    calls = {"n": 0}

    def rj(x):
        calls["n"] += 1
        return (A @ x - b, A) if calls["n"] == 1 else (np.full(len(b), bad), np.full_like(A, bad))
    # max_broyden = 0: every accepted step recomputes the Jacobian, the second one is not finite
    res = levenberg_marquardt(rj, lambda x: A @ x - b, np.zeros(4), max_iterations=100,
                              options=LMOptions(max_step=1e3, max_broyden=0))
    assert res.stopped == "damping" and res.steps == 1 and res.iterations == 2
    assert np.isfinite(res.cost) and res.cost == pytest.approx(float(np.sum((A @ res.x - b) ** 2)))
    assert res.cost < float(b @ b)  # the accepted step is kept
