"""The general projection path through qpsolvers: weighted norms and extra linear constraints.

    minimise 1/2 (u - u0)^T W (u - u0)
    subject to  lo <= u <= hi,  a . u <= c  (or a . u = c),  G u <= h  (optional extra rows)

with W symmetric positive definite (the identity by default). `qp_project` hands the QP to any
installed qpsolvers backend (``qpsolvers.available_solvers``) in float64, then checks the answer
itself: a QP solver's own status is not trusted. Every candidate is accepted only if

* it is primal feasible (the box, the constraint and the extra rows, each row normalised, to
  ``tol`` times the problem's scale), and
* it is stationary: a nonnegative least-squares fit (``scipy.optimize.nnls``) of multipliers on
  the active rows (inequalities and bounds with slack <= the same tolerance; equalities with
  free sign) makes ``W (u - u0) + J^T mu`` vanish to ``tol`` times the gradient's scale, so no
  feasible descent direction exists.

A candidate that fails the check is reported like an empty set (``feasible=False``), and the
action is then the candidate (or u0) clipped into the box, so it always lies in the control set.

Not jitted and not batched: one numpy problem per call, for what the exact 1-D-dual operator of
`hjgym.filters.projection` cannot do (a weighted norm, several constraints). Only box control
sets: a ball is a second-order cone constraint, outside a QP; `project_ball` handles it exactly
for the identity weight.

ProxQP (proxsuite) needs its settings tightened: at its defaults it returns wrong optima while
reporting success on a sizeable fraction of these small problems (its duality-gap tolerance is
1e-4 absolute and the gap is not checked), and with tight tolerances its infeasibility detection
still calls about 1-2 % of feasible problems infeasible. The duality gap is quadratic in the
error where a bound is weakly active (u0 on a bound, zero multiplier), so a gap of 1e-10 still
leaves errors of ~1e-5 in u: `PROXQP_SETTINGS` (the default for ``solver="proxqp"``) checks the
gap at 1e-14 absolute, starts from no initial guess and solves the closest feasible problem
instead of stopping at a (possibly spurious) infeasibility verdict (capped at 200 iterations,
which is where a truly infeasible problem ends); the KKT check then decides feasibility. On
well-posed problems it then agrees with an exact solver to ~2e-8; on degenerate ones (a feasible
set without interior, zero-width box sides) it can still run to its iteration limit and fail the
check (reported as empty). See bench/RESULTS.md (filters section) for the evidence.

What the check certifies is a backward error: the point is the exact projection for constraint
data perturbed by about ``tol`` (relative). The forward error in u is that times the problem's
conditioning, large when a tiny component of a carries the constraint (|a_i| << |a|).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import qpsolvers
from scipy.optimize import nnls

from hjgym.sets import Box, InputSet

__all__ = [
    "DAQP_SETTINGS",
    "PROXQP_SETTINGS",
    "QPProjectionResult",
    "default_solver_options",
    "kkt_check",
    "qp_project",
]

#: settings of ProxQP that make it agree with an exact active-set solver to ~2e-8 on well-posed problems
PROXQP_SETTINGS = {
    "eps_abs": 1e-10,
    "eps_rel": 0.0,
    "check_duality_gap": True,
    "eps_duality_gap_abs": 1e-14,
    "eps_duality_gap_rel": 0.0,
    "primal_infeasibility_solving": True,
    # solving "the closest feasible problem" of a truly infeasible one runs to the iteration limit
    # (10000 outer iterations by default: 1-2 s, with the tolerances above); feasible ones take
    # ~10-20, and 200 loses none of them (100 starts to: errors of 3e-6)
    "max_iter": 200,
}

#: DAQP (an exact active-set method) with its feasibility and optimality tolerances tightened from 1e-6
#: (at 1e-12 it calls some exactly tight problems infeasible)
DAQP_SETTINGS = {"primal_tol": 1e-10, "dual_tol": 1e-10}


def default_solver_options(solver: str) -> dict:
    """The options `qp_project` passes to ``solver`` unless overridden."""
    if solver == "proxqp":
        from proxsuite import proxqp

        return {**PROXQP_SETTINGS, "initial_guess": proxqp.InitialGuess.NO_INITIAL_GUESS}
    if solver == "daqp":
        # DAQP's primal tolerance defaults to 1e-6: a point that far off a constraint would fail the check
        return dict(DAQP_SETTINGS)
    return {}


@dataclass(frozen=True)
class QPProjectionResult:
    """Like `ProjectionResult` (``action``, ``feasible``, ``multiplier``), in numpy, plus diagnostics.

    ``status`` is ``"solved"`` (the KKT check passed), ``"empty"`` (the set is provably empty:
    a zero row with a violated right-hand side, or, with no extra rows, the box misses the
    constraint), ``"failed_check"`` (the solver's point failed the KKT check) or
    ``"no_solution"`` (the solver returned no point). ``multiplier`` is the KKT multiplier of the
    row ``a . u <= c`` (same convention as the exact solver: ``W (u - u0) + multiplier * a + ... = 0``),
    NaN unless solved; ``extra_multipliers`` those of the extra rows.
    """

    action: np.ndarray
    feasible: bool
    multiplier: float
    status: str
    solver: str
    solver_found: bool  # what the solver itself reported
    primal_violation: float  # largest violation of a (normalised) constraint row or bound
    kkt_residual: float  # || W (u - u0) + J^T mu || with the best nonnegative active multipliers
    extra_multipliers: np.ndarray | None = None


def _check_weight(weight, m: int) -> tuple[np.ndarray, float]:
    """The weight as a float64 SPD matrix, and its largest eigenvalue."""
    if weight is None:
        return np.eye(m), 1.0
    w = np.asarray(weight, dtype=np.float64)
    if w.shape != (m, m):
        raise ValueError(f"weight must be an {m} x {m} matrix; got shape {w.shape}")
    if not np.all(np.isfinite(w)) or np.max(np.abs(w - w.T)) > 1e-10 * np.max(np.abs(w)):
        raise ValueError("weight must be a finite symmetric matrix")
    w = 0.5 * (w + w.T)
    eig = np.linalg.eigvalsh(w)
    if not eig[0] > 1e-12 * max(eig[-1], 0.0):
        raise ValueError(f"weight must be positive definite; its smallest eigenvalue is {eig[0]:.3g}")
    return w, float(eig[-1])


def _check_solver(solver: str) -> None:
    available = sorted(qpsolvers.available_solvers)
    if solver not in available:
        raise ValueError(f"unknown or uninstalled QP solver {solver!r}; installed qpsolvers backends: {available}")


def kkt_check(u, u0, weight, lo, hi, G, h, A, b, tol: float = 1e-7, weight_norm: float | None = None,
              scale: float | None = None):
    """Primal violation, stationarity residual and multipliers of a candidate ``u``.

    Rows of ``G`` (inequalities ``G u <= h``) and ``A`` (equalities ``A u = b``) are used as given
    (normalise them first for distances). ``scale`` defaults to 1 + the largest of |lo|, |hi|,
    |u0|; ``weight_norm`` to the spectral norm of ``weight``. Returns
    ``(ok, violation, residual, mu_G, mu_A)``.
    """
    u = np.asarray(u, dtype=np.float64)
    if scale is None:
        scale = 1.0 + max(np.abs(lo).max(), np.abs(hi).max(), np.abs(u0).max())
    feas_tol = tol * scale
    m, ng, na = u.shape[0], G.shape[0], A.shape[0]
    slack_g = h - G @ u
    res_a = A @ u - b
    below, above = u - lo, hi - u
    viol = max(0.0, -below.min(), -above.min(), -slack_g.min(initial=0.0), np.abs(res_a).max(initial=0.0))
    # candidate multiplier columns: inequalities, equalities (+ and -: a free sign through nnls),
    # lower and upper bounds; the active ones enter the fit
    eye = np.eye(m)
    columns = np.concatenate([G, A, -A, -eye, eye])
    active = np.concatenate([slack_g <= feas_tol, np.ones(2 * na, bool), below <= feas_tol, above <= feas_tol])
    grad = weight @ (u - u0)
    J = columns[active].T
    if J.shape[1]:
        mu_active, residual = nnls(J, -grad)
    else:
        mu_active, residual = np.zeros(0), float(np.sqrt(grad @ grad))
    w_norm = np.linalg.norm(weight, 2) if weight_norm is None else weight_norm
    ok = bool(viol <= feas_tol and residual <= tol * w_norm * scale and np.isfinite(u).all())
    mu = np.zeros(active.shape[0])
    mu[active] = mu_active
    return ok, float(viol), float(residual), mu[:ng], mu[ng: ng + na] - mu[ng + na: ng + 2 * na]


_BOUNDS: dict[int, tuple] = {}


def _box_bounds(box: Box):
    """float64 bounds of a Box and their largest magnitude, converted once per Box object."""
    hit = _BOUNDS.get(id(box))
    if hit is not None and hit[0] is box:
        return hit[1], hit[2], hit[3]
    lo = np.asarray(box.lo, dtype=np.float64)
    hi = np.asarray(box.hi, dtype=np.float64)
    if len(_BOUNDS) >= 64:
        _BOUNDS.clear()
    bound = float(max(np.abs(lo).max(), np.abs(hi).max()))
    _BOUNDS[id(box)] = (box, lo, hi, bound)  # the Box is kept, so its id is not reused meanwhile
    return lo, hi, bound


def qp_project(u0, a, c, control_set: InputSet, *, weight=None, equality: bool = False, extra_G=None, extra_h=None,
               solver: str = "proxqp", tol: float = 1e-7, **solver_options) -> QPProjectionResult:
    """The W-weighted projection of ``u0`` onto box ∩ {a . u <= c} (or = c) ∩ {extra_G u <= extra_h}.

    ``solver`` is any name in ``qpsolvers.available_solvers``; ``solver_options`` go to it on top
    of `default_solver_options`. ``tol`` is the relative tolerance of the KKT check.
    """
    if not isinstance(control_set, Box):
        raise ValueError(f"the qpsolvers projection path supports Box control sets (as bounds lb/ub); got "
                         f"{type(control_set).__name__}. For a Ball with the identity weight use "
                         f"hjgym.filters.projection.project_ball (exact).")
    _check_solver(solver)
    lo, hi, bound = _box_bounds(control_set)
    m = lo.shape[0]
    u0 = np.asarray(u0, dtype=np.float64).reshape(-1)
    a = np.asarray(a, dtype=np.float64).reshape(-1)
    c = float(c)
    if u0.shape != (m,) or a.shape != (m,):
        raise ValueError(f"u0 and a must have shape ({m},) for this box; got {u0.shape} and {a.shape}")
    if not (np.isfinite(u0).all() and np.isfinite(a).all() and np.isfinite(c)):
        raise ValueError("u0, a and c must be finite")
    W, w_norm = _check_weight(weight, m)
    if (extra_G is None) != (extra_h is None):
        raise ValueError("extra_G and extra_h go together")
    if extra_G is None:
        Gx, hx = np.zeros((0, m)), np.zeros(0)
    else:
        Gx = np.atleast_2d(np.asarray(extra_G, dtype=np.float64))
        hx = np.atleast_1d(np.asarray(extra_h, dtype=np.float64)).reshape(-1)
        if Gx.shape[1] != m or Gx.shape[0] != hx.shape[0]:
            raise ValueError(f"extra_G must be (k, {m}) and extra_h (k,); got {Gx.shape} and {hx.shape}")
        if not (np.all(np.isfinite(Gx)) and np.all(np.isfinite(hx))):
            raise ValueError("extra_G and extra_h must be finite")

    scale_u = 1.0 + max(bound, float(np.abs(u0).max()))

    def result(action, feasible, status, found=False, viol=np.nan, res=np.nan, mult=np.nan, extra=None):
        action = np.clip(np.where(np.isfinite(action), action, u0), lo, hi)
        return QPProjectionResult(action, bool(feasible), float(mult), status, solver, bool(found), float(viol),
                                  float(res), extra)

    # normalise every row (so slacks are distances); a zero row is the constant test 0 <= rhs
    rows = np.concatenate([a[None], Gx])
    rhs = np.concatenate([[c], hx])
    norms = np.linalg.norm(rows, axis=1)
    zero = norms <= 1e-12 * (1.0 + np.abs(rows).max())
    bad_zero = zero & (rhs < -tol * scale_u)
    if equality and zero[0] and abs(c) > tol * scale_u:
        bad_zero[0] = True
    if np.any(bad_zero):
        return result(u0, False, "empty")
    safe = np.where(zero, 1.0, norms)
    rows_n, rhs_n = rows / safe[:, None], rhs / safe
    keep = ~zero
    if equality:
        A, b = rows_n[:1][keep[:1]], rhs_n[:1][keep[:1]]
        G, h = rows_n[1:][keep[1:]], rhs_n[1:][keep[1:]]
    else:
        A, b = np.zeros((0, m)), np.zeros(0)
        G, h = rows_n[keep], rhs_n[keep]
    # with no extra rows, emptiness is decidable exactly: the box must reach the constraint
    if extra_G is None and not zero[0]:
        ends = np.stack([rows_n[0] * lo, rows_n[0] * hi])
        lo_val, hi_val = ends.min(axis=0).sum(), ends.max(axis=0).sum()
        if lo_val > rhs_n[0] + tol * scale_u or (equality and hi_val < rhs_n[0] - tol * scale_u):
            return result(u0, False, "empty")

    problem = qpsolvers.Problem(W, -W @ u0, G if G.shape[0] else None, h if G.shape[0] else None,
                                A if A.shape[0] else None, b if A.shape[0] else None, lo, hi)

    def attempt(options):
        try:
            sol = qpsolvers.solve_problem(problem, solver=solver, **options)
        except qpsolvers.SolverError:
            return False, None
        x = None if sol.x is None else np.asarray(sol.x, dtype=np.float64)
        if x is not None and (x.shape != (m,) or not np.all(np.isfinite(x))):
            x = None
        return bool(sol.found), x

    found, x = attempt({**default_solver_options(solver), **solver_options})
    if x is None and default_solver_options(solver):
        # the tightened defaults can make a solver give up on a degenerate problem (DAQP at 1e-12
        # on a feasible set reduced to a point): once more at the solver's own settings
        found, x = attempt(dict(solver_options))
    if x is None:
        return result(u0, False, "no_solution", found)
    ok, viol, res, mu_g, mu_a = kkt_check(x, u0, W, lo, hi, G, h, A, b, tol, w_norm, scale_u)
    if not ok:
        return result(x, False, "failed_check", found, viol, res)
    # the multipliers of the original (unnormalised) rows
    mu_rows = np.zeros(rows.shape[0])
    kept = np.flatnonzero(keep)
    if equality:
        if keep[0]:
            mu_rows[0] = mu_a[0]
        mu_rows[kept[kept > 0]] = mu_g
    else:
        mu_rows[kept] = mu_g
    mu_rows = mu_rows / safe
    extra = mu_rows[1:] if extra_G is not None else None
    return result(x, True, "solved", found, viol, res, mu_rows[0], extra)
