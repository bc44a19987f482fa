"""The qpsolvers projection path (hjgym.filters.qp): against the exact solver, a brute force, and
its own KKT check (a solver's wrong answer must come out as feasible=False)."""

from __future__ import annotations

import itertools

import jax
import numpy as np
import pytest
import qpsolvers
from hypothesis import assume, given, settings
from hypothesis import strategies as st

import hjgym.filters.qp as qp_module
from hjgym.filters.projection import project_box
from hjgym.filters.qp import PROXQP_SETTINGS, qp_project
from hjgym.sets import Ball, Box

SOLVERS = [s for s in ("proxqp", "daqp") if s in qpsolvers.available_solvers]
jit_box = jax.jit(project_box, static_argnames="equality")
f32 = np.float32


def brute_force(u0, W, rows, rhs, n_eq=0):
    """The QP optimum by enumerating active sets: min 1/2 (u-u0)^T W (u-u0), rows[:n_eq] u = rhs,
    rows[n_eq:] u <= rhs. The optimum lies in the relative interior of a face, where it is the
    minimiser over the face's affine hull, so the best feasible candidate over all sets of at
    most m linearly independent rows (the equalities always in) is it. None if empty."""
    m = u0.shape[0]
    ineq = range(n_eq, rows.shape[0])
    best, best_f = None, np.inf
    for k in range(0, m - n_eq + 1):
        for subset in itertools.combinations(ineq, k):
            idx = list(range(n_eq)) + list(subset)
            J = rows[idx]
            if J.shape[0] and np.linalg.matrix_rank(J) < J.shape[0]:
                continue
            kkt = np.block([[W, J.T], [J, np.zeros((len(idx), len(idx)))]])
            sol = np.linalg.solve(kkt, np.concatenate([W @ u0, rhs[idx]]))
            u = sol[:m]
            if np.all(rows[n_eq:] @ u <= rhs[n_eq:] + 1e-9) and np.allclose(rows[:n_eq] @ u, rhs[:n_eq], atol=1e-9):
                f = 0.5 * (u - u0) @ W @ (u - u0)
                if f < best_f - 1e-15:
                    best, best_f = u, f
    return best


def r32(x):
    """Box stores float32 bounds: draw them that way so the float64 references see the same box."""
    return np.asarray(x, np.float32).astype(np.float64)


def identity_rows(a, c, lo, hi):
    """rows and right-hand sides of a . u <= c and the box, for `brute_force`."""
    brows, bh = box_rows(lo, hi)
    return np.concatenate([a[None], brows]), np.concatenate([[c], bh])


def box_rows(lo, hi):
    m = lo.shape[0]
    return np.concatenate([np.eye(m), -np.eye(m)]), np.concatenate([hi, -lo])


# ---- against the exact solver (identity weight) ---------------------------------------------

@st.composite
def well_posed(draw):
    """Box problems with a Slater point, away from the feasibility boundary, a well-conditioned a."""
    m = draw(st.integers(1, 3))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    lo = rng.uniform(-2, 0.5, m).astype(f32)
    hi = (lo + rng.uniform(0.2, 2.5, m)).astype(f32)
    u0 = rng.uniform(-3, 3, m).astype(f32)
    if rng.random() < 0.3:
        u0 = np.clip(u0, lo, hi)  # u0 feasible for the box, possibly on a bound
    a = (rng.choice([-1, 1], m) * rng.uniform(0.2, 2, m) * (rng.random(m) > 0.2)).astype(f32)
    assume(np.any(a))
    equality = bool(rng.random() < 0.4)
    gmin = float(np.sum(np.minimum(a * lo, a * hi)))
    gmax = float(np.sum(np.maximum(a * lo, a * hi)))
    span = gmax - gmin
    regime = rng.integers(0, 3)
    if regime == 0 or equality:
        c = f32(gmin + rng.uniform(0.02, 0.98) * span)
    elif regime == 1:
        c = f32(gmin + rng.uniform(0.02, 2.0) * span)
    else:  # empty
        c = f32(gmin - rng.uniform(0.02, 1.0) * max(span, 0.1))
    return u0, a, c, lo, hi, equality


@pytest.mark.slow  # 7 s on 2 cores: past the fast loop's budget of 3 s a test
@pytest.mark.parametrize("solver", SOLVERS)
@settings(max_examples=150, deadline=None)
@given(problem=well_posed())
def test_agrees_with_exact_solver(solver, problem):
    u0, a, c, lo, hi, equality = problem
    box = Box(lo, hi)
    exact = jit_box(u0, a, c, box, equality=equality)
    res = qp_project(u0, a, c, box, equality=equality, solver=solver)
    assert bool(exact.feasible) == res.feasible, (res.status, bool(exact.feasible))
    assert np.all(res.action >= lo) and np.all(res.action <= hi) and np.all(np.isfinite(res.action))
    if not res.feasible:
        assert res.status == "empty"
        return
    assert res.status == "solved"
    scale = 1.0 + np.abs(u0).max() + np.abs(lo).max() + np.abs(hi).max()
    np.testing.assert_allclose(res.action, np.asarray(exact.action), rtol=0, atol=2e-6 * scale)
    slack = float(a.astype(np.float64) @ res.action - float(c))
    assert (abs(slack) if equality else slack) <= 1e-7 * scale * (1 + np.abs(a).sum())


@pytest.mark.slow  # 4 s on 2 cores: past the fast loop's budget of 3 s a test
def test_proxqp_settings_never_call_a_feasible_problem_empty():
    """Regression for the ProxQP settings: at tight tolerances alone it called ~1-2 % of these
    feasible problems infeasible (and at its defaults returned wrong optima)."""
    rng = np.random.default_rng(0)
    for _ in range(300):
        m = int(rng.integers(1, 4))
        lo = rng.uniform(-2, 0, m)
        hi = lo + rng.uniform(0.1, 3, m)
        lo, hi = r32(lo), r32(hi)
        u0, a = rng.uniform(-3, 3, m), rng.normal(size=m)
        c = np.sum(np.minimum(a * lo, a * hi)) + rng.uniform(0.01, 2)
        res = qp_project(u0, a, c, Box(lo, hi), solver="proxqp")
        assert res.feasible, res
        ref = brute_force(u0, np.eye(m), *identity_rows(a, c, lo, hi))
        np.testing.assert_allclose(res.action, ref, rtol=0, atol=1e-7)


def test_kkt_check_rejects_proxqp_default_answers():
    """ProxQP at (close to) its own defaults: wrong answers must be rejected, accepted ones right."""
    from proxsuite import proxqp

    defaults = {"eps_abs": 1e-5, "eps_rel": 0.0, "check_duality_gap": False, "eps_duality_gap_abs": 1e-4,
                "eps_duality_gap_rel": 0.0, "max_iter": 10000,
                "primal_infeasibility_solving": False,
                "initial_guess": proxqp.InitialGuess.EQUALITY_CONSTRAINED_INITIAL_GUESS}
    assert set(PROXQP_SETTINGS) <= set(defaults)  # every tightened setting is put back
    rng = np.random.default_rng(1)
    rejected = 0
    for _ in range(200):
        m = int(rng.integers(1, 4))
        lo = rng.uniform(-2, 0, m)
        hi = lo + rng.uniform(0.1, 3, m)
        lo, hi = r32(lo), r32(hi)
        u0, a = rng.uniform(-3, 3, m), rng.normal(size=m)
        c = np.sum(np.minimum(a * lo, a * hi)) + rng.uniform(0.01, 2)
        res = qp_project(u0, a, c, Box(lo, hi), solver="proxqp", **defaults)
        ref = brute_force(u0, np.eye(m), *identity_rows(a, c, lo, hi))
        if res.feasible:
            # an accepted answer is the optimum of a problem perturbed by the check's tolerance
            # (1e-7 relative): its forward error is that times the problem's scale and conditioning
            scale = 1.0 + np.max(np.abs(u0)) + np.max(np.maximum(np.abs(lo), np.abs(hi))) + abs(c)
            np.testing.assert_allclose(res.action, ref, rtol=0, atol=1e-5 * scale)
        else:
            rejected += 1
            assert res.status == "failed_check"
    # Which answers ProxQP gets wrong depends on the CPU (proxsuite loads another compiled module
    # with AVX-512): how many are rejected is not asserted; test_wrong_solution_is_reported_infeasible
    # makes the rejection deterministic with a solver that lies.
    assert rejected < 200  # the check is not rejecting everything


# ---- weighted problems and extra constraints ------------------------------------------------

@pytest.mark.parametrize("solver", SOLVERS)
def test_weighted_hand_checked(solver):
    """W = diag(1, 100), u0 = (1, 1), u1 + u2 <= 0 in [-1, 1]^2: (u - u0) + lambda (1, 1) = 0 with
    W, so u1 = 1 - lambda, u2 = 1 - lambda / 100, and u1 + u2 = 0 gives lambda = 2 / 1.01."""
    lam = 2 / 1.01
    res = qp_project([1.0, 1.0], [1.0, 1.0], 0.0, Box([-1, -1], [1, 1]), weight=np.diag([1.0, 100.0]), solver=solver)
    assert res.status == "solved" and res.feasible
    np.testing.assert_allclose(res.action, [1 - lam, 1 - lam / 100], atol=1e-8)
    assert abs(res.multiplier - lam) < 1e-6


@pytest.mark.parametrize("solver", SOLVERS)
def test_weighted_random_against_brute_force(solver):
    rng = np.random.default_rng(2)
    for _ in range(60):
        m = int(rng.integers(2, 4))
        L = rng.normal(size=(m, m))
        W = L @ L.T + 0.1 * np.eye(m)
        lo = rng.uniform(-2, 0, m)
        hi = lo + rng.uniform(0.2, 3, m)
        lo, hi = r32(lo), r32(hi)
        u0, a = rng.uniform(-3, 3, m), rng.normal(size=m)
        c = np.sum(np.minimum(a * lo, a * hi)) + rng.uniform(0.05, 2)
        equality = bool(rng.random() < 0.3)
        if equality:
            c = np.sum(np.minimum(a * lo, a * hi)) + rng.uniform(0.1, 0.9) * np.sum(np.abs(a) * (hi - lo))
        res = qp_project(u0, a, c, Box(lo, hi), weight=W, equality=equality, solver=solver)
        assert res.status == "solved", res
        brows, bh = box_rows(lo, hi)
        ref = brute_force(u0, W, np.concatenate([a[None], brows]), np.concatenate([[c], bh]), n_eq=int(equality))
        np.testing.assert_allclose(res.action, ref, rtol=0, atol=1e-6)
        # the multiplier: W (u - u0) + lambda a is zero on the components strictly inside the box
        inside = (res.action > lo + 1e-6) & (res.action < hi - 1e-6)
        np.testing.assert_allclose((W @ (res.action - u0) + res.multiplier * a)[inside], 0.0, atol=1e-5)


@pytest.mark.parametrize("solver", SOLVERS)
def test_extra_constraints_respected(solver):
    rng = np.random.default_rng(3)
    for _ in range(60):
        m = int(rng.integers(2, 4))
        k = int(rng.integers(1, 4))
        lo, hi = r32(rng.uniform(-2, -0.5, m)), r32(rng.uniform(0.5, 2, m))
        u0 = rng.uniform(-3, 3, m)
        a = rng.normal(size=m)
        G = rng.normal(size=(k, m))
        # right-hand sides that keep the origin (inside the box) strictly feasible
        c = rng.uniform(0.05, 1.5)
        h = rng.uniform(0.05, 1.5, k)
        W = np.diag(rng.uniform(0.5, 3, m)) if rng.random() < 0.5 else None
        res = qp_project(u0, a, c, Box(lo, hi), weight=W, extra_G=G, extra_h=h, solver=solver)
        assert res.status == "solved", res
        u = res.action
        assert a @ u <= c + 1e-7 and np.all(G @ u <= h + 1e-7)
        assert np.all(u >= lo) and np.all(u <= hi)
        brows, bh = box_rows(lo, hi)
        ref = brute_force(u0, np.eye(m) if W is None else W, np.concatenate([a[None], G, brows]),
                          np.concatenate([[c], h, bh]))
        np.testing.assert_allclose(u, ref, rtol=0, atol=1e-6)
        assert res.extra_multipliers.shape == (k,) and np.all(res.extra_multipliers >= 0)


def test_extra_constraints_can_empty_the_set():
    # u1 <= -1.5 with u1 >= -1 in the box: empty, whatever the solver says
    for solver in SOLVERS:
        res = qp_project([0.0, 0.0], [1.0, 1.0], 1.0, Box([-1, -1], [1, 1]), extra_G=[[1.0, 0.0]],
                         extra_h=[-1.5], solver=solver)
        assert not res.feasible and res.status in ("failed_check", "no_solution")
        assert np.all(np.abs(res.action) <= 1)


# ---- argument checks ------------------------------------------------------------------------

def test_unknown_solver_lists_installed_ones():
    with pytest.raises(ValueError, match="installed") as err:
        qp_project([0.0], [1.0], 0.0, Box([-1], [1]), solver="no_such_solver")
    for name in qpsolvers.available_solvers:
        assert name in str(err.value)


def test_ball_is_refused_with_a_pointer():
    with pytest.raises(ValueError, match="Box"):
        qp_project([0.0, 0.0], [1.0, 0.0], 0.0, Ball([0.0, 0.0], 1.0))


@pytest.mark.parametrize("weight", [np.diag([1.0, -1.0]), np.array([[1.0, 2.0], [0.0, 1.0]]), np.eye(3)])
def test_bad_weight(weight):
    with pytest.raises(ValueError, match="weight"):
        qp_project([0.0, 0.0], [1.0, 0.0], 0.0, Box([-1, -1], [1, 1]), weight=weight)


@pytest.mark.parametrize("solver", SOLVERS)
def test_zero_constraint_row(solver):
    box = Box([-1.0, -1.0], [1.0, 1.0])
    res = qp_project([2.0, 0.5], [0.0, 0.0], -0.1, box, solver=solver)
    assert res.status == "empty" and not res.feasible
    res = qp_project([2.0, 0.5], [0.0, 0.0], 0.3, box, solver=solver)
    assert res.feasible and res.multiplier == 0.0
    np.testing.assert_allclose(res.action, [1.0, 0.5], atol=1e-8)


# ---- a solver that lies ---------------------------------------------------------------------

@pytest.mark.parametrize("bad_x, status", [
    (np.array([0.0, 0.0]), "failed_check"),  # feasible, not optimal: a descent direction exists
    (np.array([0.9, 0.9]), "failed_check"),  # violates u1 + u2 <= 1
    (np.array([1.5, -0.5]), "failed_check"),  # outside the box
    (np.array([0.5 + 1e-4, 0.5 - 1e-4]), "failed_check"),  # on the constraint, slightly off the optimum
    (np.array([np.nan, 0.0]), "no_solution"),
    (None, "no_solution"),
])
def test_wrong_solution_is_reported_infeasible(monkeypatch, bad_x, status):
    """The true answer of the problem is (0.5, 0.5); a solver claiming anything else with success
    must not get through."""
    box = Box([-1.0, -1.0], [1.0, 1.0])
    good = qp_project([2.0, 2.0], [1.0, 1.0], 1.0, box, solver=SOLVERS[0])
    assert good.feasible and np.allclose(good.action, [0.5, 0.5], atol=1e-7)

    def liar(problem, solver=None, **kwargs):
        sol = qpsolvers.Solution(problem)
        sol.found = True
        sol.x = None if bad_x is None else bad_x.copy()
        return sol

    monkeypatch.setattr(qp_module.qpsolvers, "solve_problem", liar)
    res = qp_project([2.0, 2.0], [1.0, 1.0], 1.0, box, solver=SOLVERS[0])
    assert not res.feasible and res.status == status
    assert res.solver_found or bad_x is None
    assert np.all(np.isfinite(res.action)) and np.all(np.abs(res.action) <= 1.0)
