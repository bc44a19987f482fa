"""The grid HJ reachability solver: WENO/ENO upwinding, Lax-Friedrichs, TVD Runge-Kutta.

``solve(dynamics, grid, target, horizon, mode)`` solves the paper's HJI-VI (section III)

    min{ D_t V + H(x, grad V), l(x) - V } = 0,   V(x, T) = l(x)

backwards from t = T, for safety (the control maximises) or liveness (it minimises), and returns
a `GridValueFunction`: the value at the requested times, or the converged value function.

``mode="reach_avoid"`` with an ``obstacle`` o(x) solves the reach-avoid HJI-VI of Fisac et al.
2015 ("Reach-avoid problems with time-varying dynamics, targets and constraints"):

    max{ min{ D_t V + H(x, grad V), l(x, t) - V }, -o(x, t) - V } = 0,   V(x, T) = max{l, -o}

(the control minimises, as in liveness): V(x, t) <= 0 where some control reaches the target
{l <= 0} by T, for every disturbance, without entering the obstacle {o <= 0} on the way. o has
the sign of a safety problem's l (positive outside the obstacles), so an arena's obstacle
function serves as it is. The target and the obstacle may depend on time (a callable of (x, t),
or arrays sampled at the output times; `hjgym.reach.grid.fields`); V is then time-varying.
"""

from __future__ import annotations

import math
import time as _time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from hjgym import _files as io
from hjgym.dynamics.base import ControlAffineDynamics, mode_sign
from hjgym.reach.grid import schemes
from hjgym.reach.grid.coefficients import sample_dynamics
from hjgym.reach.grid.fields import as_field, node_states, on_nodes
from hjgym.reach.grid.grid import Grid
from hjgym.reach.grid.kernel import (
    KernelSpec,
    build_advance,
    integrator_stages,
    max_abs_difference,
    to_work_layout,
)

__all__ = ["ACCURACY", "Convergence", "SolverSettings", "evaluate_target", "solve"]

DISSIPATION = ("global", "local")
SEMANTICS = ("vi", "hj_reachability")
BOUNDARIES = ("extrapolate_away_from_zero", "extrapolate")

#: named presets, as in hj_reachability's ``SolverSettings.with_accuracy``
ACCURACY = {
    "low": ("first_order", "rk1"),
    "medium": ("eno2", "rk2"),
    "high": ("weno3", "rk3"),
    "very_high": ("weno5", "rk3"),
}


def _check_choice(kind: str, value: str, valid) -> None:
    if value not in valid:
        raise ValueError(f"unknown {kind} {value!r}; expected one of {sorted(valid)}")


@dataclass(frozen=True)
class SolverSettings:
    """Numerical settings of the grid solver.

    * ``scheme``: upwind derivative, one of ``first_order``, ``eno2``, ``weno3``, ``weno5``.
    * ``integrator``: TVD Runge-Kutta of order 1-3 (``rk1``, ``rk2``, ``rk3``).
    * ``dissipation``: Lax-Friedrichs coefficients. ``"local"``: alpha_i(x) at each node, the
      bound over all gradients (for control-affine dynamics this is what hj_reachability's
      ``global_lax_friedrichs`` and ``local_lax_friedrichs`` both compute); ``"global"``: the
      maximum of alpha_i over the whole grid (textbook LF, more dissipative).
    * ``cfl``: the time step is ``cfl / max_x sum_i alpha_i(x) / dx_i``, shortened to land on
      every output and convergence-check time.
    * ``semantics``: ``"vi"`` is the paper's HJI-VI (V <- min(V, l) after each step);
      ``"hj_reachability"`` clamps the numerical Hamiltonian to <= 0 instead (hj_reachability's
      ``backwards_reachable_tube``), so that benchmarks compare like with like.
    * ``boundary``: ghost values at non-periodic edges.
    """

    scheme: str = "weno5"
    integrator: str = "rk3"
    dissipation: str = "local"
    cfl: float = 0.75
    semantics: str = "vi"
    boundary: str = "extrapolate_away_from_zero"

    def __post_init__(self):
        schemes.get_scheme(self.scheme)
        integrator_stages(self.integrator)
        _check_choice("dissipation", self.dissipation, DISSIPATION)
        _check_choice("semantics", self.semantics, SEMANTICS)
        _check_choice("boundary condition", self.boundary, BOUNDARIES)
        if not (0 < self.cfl <= 1):
            raise ValueError(f"cfl must be in (0, 1]; got {self.cfl}")

    @classmethod
    def with_accuracy(cls, accuracy: str, **kwargs) -> SolverSettings:
        _check_choice("accuracy", accuracy, ACCURACY)
        scheme, integrator = ACCURACY[accuracy]
        return cls(scheme=scheme, integrator=integrator, **kwargs)

    def describe(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Convergence:
    """Stop when max |V(tau) - V(tau - window)| < tol (tau is the time to go).

    With ``band`` set, the change is measured only where |V| < band (at either time): the
    zero level set, the BRT's boundary, is then what must have stopped moving. In a safety
    problem V far from the obstacles keeps decreasing for as long as a trajectory needs to come
    back around (for the Dubins car, a full turn, about 8 s), while the BRT settles much sooner.
    """

    tol: float = 1e-3
    window: float = 0.1
    band: float | None = None

    def __post_init__(self):
        if not (self.tol > 0 and self.window > 0) or (self.band is not None and not self.band > 0):
            raise ValueError(f"convergence needs tol > 0 and window > 0; got {self}")


class _StaticCallable(eqx.Module):
    """A plain function as a (static) pytree, so that it can be passed to a jitted function."""

    fn: Callable = eqx.field(static=True)

    def __call__(self, x):
        return self.fn(x)


@jax.jit
def _target_on_grid(target, states):
    return on_nodes(target, states)


def evaluate_target(target, grid: Grid) -> np.ndarray:
    """l on the grid: from a callable of one state (vmapped), or an array of the grid's shape."""
    if callable(target):
        if not isinstance(target, eqx.Module):
            target = _StaticCallable(target)
        values = np.asarray(_target_on_grid(target, node_states(grid)), dtype=np.float32)
        if values.shape != grid.shape:
            raise ValueError(f"target must return a scalar per state; got shape {values.shape[grid.ndim:]}")
    else:
        values = np.asarray(target, dtype=np.float32)
        if values.shape != grid.shape:
            raise ValueError(f"target array has shape {values.shape}; expected the grid's {grid.shape}")
    if not np.all(np.isfinite(values)):
        raise ValueError("target function is not finite everywhere on the grid")
    return values


def _output_taus(horizon: float, times) -> np.ndarray:
    """Times to go tau = T - t at which the value is returned, sorted ascending (0 first)."""
    if times is None:
        return np.array([horizon])
    if isinstance(times, int | np.integer):
        if times < 2:
            raise ValueError(f"times as a count must be >= 2 (it includes t = 0 and t = T); got {times}")
        ts = np.linspace(0.0, horizon, int(times))
    else:
        ts = np.asarray(times, dtype=np.float64).reshape(-1)
    if ts.size == 0 or np.any(ts < -1e-12) or np.any(ts > horizon + 1e-12) or not np.all(np.isfinite(ts)):
        raise ValueError(f"times must lie in [0, horizon={horizon}]; got {ts}")
    return np.unique(np.clip(horizon - ts, 0.0, horizon))


def solve(
    dynamics: ControlAffineDynamics,
    grid: Grid,
    target: Callable | np.ndarray,
    horizon: float,
    mode: str = "safety",
    *,
    obstacle: Callable | np.ndarray | None = None,
    times: int | Sequence[float] | None = None,
    convergence: Convergence | float | None = None,
    settings: SolverSettings | None = None,
    accuracy: str | None = None,
    progress: bool = True,
    description: str = "HJ solve",
):
    """Solve the HJI-VI on ``grid`` and return a `GridValueFunction`.

    Args:
        dynamics: a `ControlAffineDynamics`.
        grid: the `Grid` (its periodic dims get periodic boundary conditions).
        target: l(x), a callable of one state or an array on the grid; or, time-varying, l(x, t):
            a callable of (state, time) or an array (len(times), *grid.shape) sampled at the
            output times (linear in t between them).
        horizon: T, the longest time to go (seconds).
        mode: ``"safety"``, ``"liveness"`` or ``"reach_avoid"`` (the sign conventions of
            `hjgym.dynamics.base`; reach-avoid needs ``obstacle``).
        obstacle: o(x) or o(x, t) of a reach-avoid problem, in the same forms as ``target``:
            the obstacle is {o <= 0}.
        times: ``None`` for V(., 0) only; an int K for K evenly spaced times in [0, T]; or the
            times t in [0, T] to keep (a time-varying value function).
        convergence: a `Convergence` (or its tolerance) to stop early once V stops changing
            (the safety case); the result then reports ``converged_at`` and is time invariant.
        settings / accuracy: numerical settings, or an accuracy preset name (``ACCURACY``).
        progress: show a tqdm bar with simulated time and the largest change of V.
    """
    from hjgym.reach.grid.value_function import GridValueFunction

    sign = mode_sign(mode)
    if (obstacle is None) == (mode == "reach_avoid"):
        raise ValueError("mode 'reach_avoid' needs an obstacle (obstacle=o, the obstacle {o <= 0})" if obstacle is None
                         else f"obstacle applies to mode 'reach_avoid'; got mode {mode!r}")
    if settings is None:
        settings = SolverSettings.with_accuracy(accuracy) if accuracy else SolverSettings()
    elif accuracy is not None:
        raise ValueError("give either settings or accuracy, not both")
    if not (np.isfinite(horizon) and horizon > 0):
        raise ValueError(f"horizon must be a positive number of seconds; got {horizon}")
    if isinstance(convergence, int | float):
        convergence = Convergence(tol=float(convergence))
    if convergence is not None and times is not None:
        raise ValueError("convergence detection returns a time-invariant value function; do not pass times")
    g = schemes.ghost_width(settings.scheme)
    for i, n in enumerate(grid.shape):
        if n < 2 * g + 1:
            raise ValueError(f"grid dimension {i} has {n} nodes; scheme {settings.scheme} needs >= {2 * g + 1}")

    started = _time.perf_counter()
    out_taus = _output_taus(float(horizon), times)
    out_times = None if times is None else float(horizon) - out_taus[::-1]
    fields = (as_field(target, grid, float(horizon), out_times, "target", evaluate_target),
              None if obstacle is None else as_field(obstacle, grid, float(horizon), out_times, "obstacle",
                                                     evaluate_target))
    time_varying = any(f is not None and f.time_varying for f in fields)
    if time_varying and convergence is not None:
        raise ValueError("a time-varying target or obstacle gives a time-varying value function: pass times, "
                         "not convergence")
    if (time_varying or obstacle is not None) and settings.semantics != "vi":
        raise ValueError("a time-varying target or an obstacle needs semantics 'vi' (the HJI-VI); "
                         f"got {settings.semantics!r}")
    w = fields[0].at(jnp.float32(0.0))
    if fields[1] is not None:
        w = jnp.maximum(w, -fields[1].at(jnp.float32(0.0)))
    l_grid = np.asarray(w[..., :grid.shape[-1]])  # V(., T)
    coeffs = sample_dynamics(dynamics, grid)
    if settings.dissipation == "global":
        coeffs = replace(coeffs, dissipation=tuple(
            None if a is None else np.full([1] * grid.ndim, np.max(a), np.float32) for a in coeffs.dissipation))
    rate = sum(a / h for a, h in zip(coeffs.dissipation, grid.spacings, strict=True) if a is not None)
    rate = float(np.max(rate)) if not isinstance(rate, float) else rate
    dt_max = settings.cfl / rate if rate > 0 else horizon

    def work(a):
        return None if a is None else to_work_layout(jnp.asarray(a), grid.shape)

    work_coeffs = replace(
        coeffs,
        drift=tuple(work(a) for a in coeffs.drift),
        control=tuple(tuple(work(a) for a in row) for row in coeffs.control),
        disturbance=tuple(tuple(work(a) for a in row) for row in coeffs.disturbance),
        dissipation=tuple(work(a) for a in coeffs.dissipation),
    )
    spec = KernelSpec(
        shape=grid.shape,
        inv_dx=tuple(1.0 / h for h in grid.spacings),
        periodic=grid.is_periodic,
        scheme=settings.scheme,
        integrator=settings.integrator,
        semantics=settings.semantics,
        boundary=settings.boundary,
        sign=sign,
        pattern=work_coeffs.pattern(),
        has_disturbance=dynamics.disturbance_set is not None,
    )
    advance = build_advance(spec)
    sets = (dynamics.control_set, dynamics.disturbance_set)
    arrays = work_coeffs.arrays()
    n_last = grid.shape[-1]

    def grid_view(w_):
        return np.asarray(w_[..., :n_last])

    boundaries = set(out_taus.tolist())
    if convergence is not None:
        k = int(math.floor(horizon / convergence.window + 1e-9))
        boundaries |= {convergence.window * (i + 1) for i in range(k)}
        boundaries.add(float(horizon))
    boundaries = sorted(b for b in boundaries if b > 0) or [float(horizon)]

    snapshots: dict[float, np.ndarray] = {}
    if 0.0 in out_taus:
        snapshots[0.0] = l_grid.copy()
    tau, steps, converged_at, last_change = 0.0, 0, None, float("nan")
    dt32 = jnp.float32(dt_max)
    chunk = max(1, int(math.ceil(horizon / dt_max / 50))) if progress else 1 << 30
    reference = w  # V at the previous convergence check
    bar = None
    if progress:
        from hjgym._progress import progress_bar

        bar = progress_bar(total=float(horizon), desc=description, unit="sim s",
                   bar_format="{l_bar}{bar}| {n:.3f}/{total:.3f} sim s [{elapsed}<{remaining}{postfix}]")
    try:
        for b in boundaries:
            interval = b - tau
            n_full = int(math.floor(interval / dt_max * (1 + 1e-9)))
            last = interval - n_full * dt_max
            if last <= 1e-9 * max(interval, 1.0):
                last = 0.0
            # in pieces of at most `chunk` steps, so that the progress bar moves
            done = 0
            while True:
                k = min(chunk, n_full - done)
                final = done + k == n_full
                w = advance(w, fields, arrays, sets, k, dt32, jnp.float32(last if final else 0.0),
                            jnp.float32(tau + done * dt_max))
                done += k
                if bar is not None and not final:
                    bar.update(tau + done * dt_max - bar.n)
                if final:
                    break
            steps += n_full + (1 if last > 0 else 0)
            tau = b
            is_check = convergence is not None and (
                abs(b / convergence.window - round(b / convergence.window)) < 1e-6 or b == horizon)
            if is_check:
                # compare the grid part only: the lanes past the last axis' end are scratch
                band = jnp.float32(np.inf if convergence.band is None else convergence.band)
                last_change = float(max_abs_difference(w[..., :n_last], reference[..., :n_last], band))
                reference = w
            if bar is not None:
                bar.update(tau - bar.n)
                if not math.isnan(last_change):
                    bar.set_postfix_str(f"max|dV|={last_change:.2e}")
            if any(abs(tau - t) < 1e-9 for t in out_taus):
                snapshots[min(out_taus, key=lambda t: abs(t - tau))] = grid_view(w)
            if is_check and last_change < convergence.tol:
                converged_at = tau
                if bar is not None:  # end the bar here, at 100%: an early stop, not a crash
                    bar.total = tau
                    bar.set_postfix_str(f"converged, max|dV|={last_change:.2e}")
                    bar.refresh()
                break
    finally:
        if bar is not None:
            bar.close()
    jax.block_until_ready(w)
    elapsed = _time.perf_counter() - started

    stats = {
        "wall_time_s": elapsed,
        "steps": steps,
        "dt_max": dt_max,
        "tau_reached": tau,
        "converged_at": converged_at,
        "last_change": None if math.isnan(last_change) else last_change,
    }
    if convergence is not None:
        values = grid_view(w)[None]
        t_values = np.array([0.0])
        horizon_eff = tau
    else:
        taus = np.array(sorted(snapshots))
        values = np.stack([snapshots[t] for t in taus[::-1]])  # ascending in t = T - tau
        t_values = float(horizon) - taus[::-1]
        horizon_eff = float(horizon)
    meta = {
        "mode": mode,
        "obstacle": obstacle is not None,
        "time_varying_boundary": time_varying,
        "dynamics_fingerprint": io.dynamics_fingerprint(dynamics),
        "horizon": horizon_eff,
        "settings": settings.describe(),
        "convergence": None if convergence is None else asdict(convergence),
        "stats": stats,
    }
    return GridValueFunction(
        grid=grid,
        values=values,
        times=t_values,
        time_invariant=convergence is not None or len(t_values) == 1,
        metadata=meta,
    )

