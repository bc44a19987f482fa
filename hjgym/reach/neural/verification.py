"""Scenario verification of a learned value function (Lin and Bansal, "Generating formal safety
assurances for high-dimensional reachability", the method DeepReach's verification uses).

Sample N states uniformly in the verification box (the problem's ``verification_box``, by
default the box the network was trained on) at time t0 and roll each out to T under the policy the
learned value induces (the optimal control of grad V, and the optimal disturbance of grad V
where the system has one), with RK4 and the inputs held over each step dt. A rollout's cost is
the smallest l(x) along it. A sample *violates* the learned value function when

* liveness: it lies in the claimed reach set {V <= delta} but its rollout never reaches the
  target (cost > 0);
* safety: it lies in the claimed safe set {V > delta} but its rollout enters the target
  (cost <= 0).

With k the largest number of violations such that sum_{i <= k} C(N, i) eps^i (1 - eps)^(N - i)
<= beta (scenario optimisation with one decision variable, delta, and k discarded samples),
delta is the level closest to 0 (liveness: delta <= 0; safety: delta >= 0) whose set holds at
most k of the N samples' violations. Then, with confidence 1 - beta, the probability that a
uniformly drawn state of the domain lies in the verified set and violates is at most eps.

The result holds for the induced policy (and, with a disturbance, for the disturbance of
grad V, not for every disturbance), the integration step and the sampling domain; it is a
statement about the policy actually run, which is what a filter that uses the set executes.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from hjgym.dynamics.base import ControlAffineDynamics, rk4_step
from hjgym.reach.neural.value_function import NeuralValueFunction

__all__ = ["ConditionalCertificate", "Scenarios", "VerificationReport", "certify", "check_samples",
           "conditional_certificate", "impossible_values", "max_violations", "rollout_costs", "sample_scenarios",
           "verify"]


@dataclass(frozen=True)
class VerificationReport:
    """What `verify` found. ``delta`` is absolute: ``vf.with_level(delta)`` has the verified set
    as its zero (sub- or super-) level set."""

    mode: str
    delta: float
    n_samples: int
    beta: float
    epsilon: float
    max_violations: int  # k
    violations_at_zero: int  # violations inside the learned set {V <= 0} / {V > 0}
    violations_at_delta: int
    learned_fraction: float  # of the sampled domain
    verified_fraction: float
    rollout_success_fraction: float  # samples whose rollout succeeds, in or out of the sets
    domain_volume: float
    verified_volume: float
    t0: float
    dt: float
    seed: int
    wall_time_s: float
    box_lo: tuple[float, ...] = ()  # the verification box the samples were drawn in
    box_hi: tuple[float, ...] = ()

    def to_dict(self) -> dict:
        return asdict(self)

    def summary(self) -> str:
        what = "reach set {V <= delta}" if self.mode == "liveness" else "safe set {V > delta}"
        return (f"{self.mode}: verified {what} with delta = {self.delta:.4g}: with confidence "
                f"1 - {self.beta:.0e}, at most a fraction {self.epsilon:g} of the domain lies in it and violates; "
                f"N = {self.n_samples}, k = {self.max_violations}; the verified set holds "
                f"{100 * self.verified_fraction:.2f}% of the domain (learned set {100 * self.learned_fraction:.2f}%, "
                f"rollouts succeeding {100 * self.rollout_success_fraction:.2f}%); volume {self.verified_volume:.4g}")


def max_violations(n: int, epsilon: float, beta: float) -> int:
    """The largest k with P[Binomial(n, epsilon) <= k] <= beta; -1 if even k = 0 fails (then
    n < log(beta) / log(1 - epsilon) samples are too few)."""
    from scipy.stats import binom

    if not (0 < epsilon < 1 and 0 < beta < 1 and n >= 1):
        raise ValueError(f"need 0 < epsilon, beta < 1 and n >= 1; got {epsilon}, {beta}, {n}")
    lo, hi = -1, n  # binom.cdf is increasing in k: bisect
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if binom.cdf(mid, n, epsilon) <= beta:
            lo = mid
        else:
            hi = mid
    return lo


@eqx.filter_jit
def _rollout_batch(vf: NeuralValueFunction, dynamics: ControlAffineDynamics, x0, t0, dt, n_steps: int):
    mode = vf.mode

    def inputs(x, t):
        _, _, grad = vf.derivatives(x, jnp.full(x.shape[:1], t))
        u = jax.vmap(lambda xi, pi: dynamics.optimal_control(xi, pi, mode))(x, grad)
        d = jax.vmap(lambda xi, pi: dynamics.optimal_disturbance(xi, pi, mode))(x, grad)
        return u, d

    def f(x, u, d):
        return jax.vmap(lambda xi, ui, di: dynamics(xi, ui, di if di.shape[0] else None))(x, u, d)

    def step(carry, k):
        x, cost = carry
        t = t0 + k * dt
        u, d = inputs(x, t)
        x = rk4_step(lambda y: f(y, u, d), x, dt)
        return (x, jnp.minimum(cost, jax.vmap(vf.target)(x))), None

    cost0 = jax.vmap(vf.target)(x0)
    (_, cost), _ = jax.lax.scan(step, (x0, cost0), jnp.arange(n_steps, dtype=jnp.float32))
    return cost


def _steps(span: float, dt: float) -> tuple[int, float]:
    """The number of steps over ``span`` and the step that lands on its end."""
    if not (dt > 0 and span > 0):
        raise ValueError(f"need dt > 0 and t0 < T; got dt={dt}, T - t0={span}")
    n = max(1, int(math.ceil(span / dt - 1e-9)))
    return n, span / n


def rollout_costs(vf: NeuralValueFunction, dynamics: ControlAffineDynamics, x0, t0: float = 0.0,
                  dt: float | None = None, batch_size: int = 8192) -> np.ndarray:
    """min over the rollout of l(x) from each state of x0 (N, n), under the induced policy."""
    n_steps, dt = _steps(vf.horizon - t0, vf.horizon / 500 if dt is None else dt)
    x0 = np.asarray(x0, np.float32)
    out = []
    for i in range(0, x0.shape[0], batch_size):
        xb = x0[i:i + batch_size]
        pad = batch_size - xb.shape[0] if x0.shape[0] > batch_size else 0
        if pad:  # one compiled shape for every batch
            xb = np.concatenate([xb, np.repeat(xb[-1:], pad, axis=0)])
        cost = np.asarray(_rollout_batch(vf, dynamics, jnp.asarray(xb), jnp.float32(t0), jnp.float32(dt), n_steps))
        out.append(cost[:cost.shape[0] - pad])
    return np.concatenate(out)


@dataclass(frozen=True)
class Scenarios:
    """N sampled states at t0, their learned values (level 0) and rollout costs."""

    states: np.ndarray
    values: np.ndarray
    costs: np.ndarray
    mode: str
    t0: float
    dt: float
    seed: int
    domain_volume: float
    wall_time_s: float
    box_lo: tuple[float, ...] = ()
    box_hi: tuple[float, ...] = ()


def _box(vf: NeuralValueFunction, box) -> tuple[np.ndarray, np.ndarray]:
    """The sampling box: ``box`` = (lo, hi), or the network's training box; it must lie inside the
    training box (outside it the network extrapolates)."""
    t_lo, t_hi = np.asarray(vf.lo, np.float64), np.asarray(vf.hi, np.float64)
    if box is None:
        return t_lo, t_hi
    lo, hi = (np.asarray(b, np.float64).reshape(-1) for b in box)
    if lo.shape != t_lo.shape or hi.shape != t_hi.shape or not (
            np.all(t_lo <= lo + 1e-9) and np.all(lo < hi) and np.all(hi <= t_hi + 1e-9)):
        raise ValueError(f"the verification box lo={lo.tolist()}, hi={hi.tolist()} must be a nonempty box inside "
                         f"the network's training box lo={t_lo.tolist()}, hi={t_hi.tolist()}")
    return lo, hi


def sample_scenarios(vf: NeuralValueFunction, dynamics: ControlAffineDynamics, n_samples: int, *, t0: float = 0.0,
                     dt: float | None = None, seed: int = 0, batch_size: int = 8192, box=None) -> Scenarios:
    """Sample ``n_samples`` states uniformly in ``box`` = (lo, hi) (None: the network's training
    box; pass the problem's ``verification_box``) and roll them out (module docstring)."""
    started = time.perf_counter()
    base = vf.with_level(0.0)
    rng = np.random.default_rng(seed)
    lo, hi = _box(vf, box)
    x0 = (lo + (hi - lo) * rng.uniform(size=(n_samples, vf.state_dim))).astype(np.float32)
    values = np.asarray(base.value(x0, jnp.float32(t0)))
    costs = rollout_costs(base, dynamics, x0, t0, dt, batch_size)
    _, dt_used = _steps(vf.horizon - t0, vf.horizon / 500 if dt is None else dt)
    return Scenarios(x0, values, costs, vf.mode, float(t0), float(dt_used), seed, float(np.prod(hi - lo)),
                     time.perf_counter() - started, tuple(lo.tolist()), tuple(hi.tolist()))


def check_samples(n_samples: int, epsilon: float, beta: float) -> None:
    """A ValueError, before any rollout, when ``n_samples`` scenarios are too few to certify
    (epsilon, beta) even with no violation; it names how many would be needed."""
    if max_violations(n_samples, epsilon, beta) < 0:
        need = math.ceil(math.log(beta) / math.log(1 - epsilon))
        raise ValueError(f"{n_samples} samples cannot certify epsilon={epsilon:g}, beta={beta:g}: need at least {need}")


def certify(scenarios: Scenarios, epsilon: float = 1e-3, beta: float = 1e-10) -> VerificationReport:
    """The verified level for (epsilon, beta) from rolled-out scenarios (module docstring).

    Raises ValueError when there are too few scenarios for (epsilon, beta) even with no
    violation.
    """
    n_samples = scenarios.values.shape[0]
    check_samples(n_samples, epsilon, beta)
    k = max_violations(n_samples, epsilon, beta)
    values, costs = scenarios.values, scenarios.costs
    if scenarios.mode == "liveness":
        fails = costs > 0.0
        viol_values = np.sort(values[fails])  # ascending: the set {V <= delta} grows with delta
        at_zero = int(np.sum(viol_values <= 0.0))
        if at_zero <= k:
            delta = 0.0
        else:
            delta = float(np.nextafter(np.float32(viol_values[k]), np.float32(-np.inf)))
        in_set = values <= delta
        learned = values <= 0.0
    else:
        fails = costs <= 0.0
        viol_values = np.sort(values[fails])[::-1]  # descending: the set {V > delta} shrinks with delta
        at_zero = int(np.sum(viol_values > 0.0))
        delta = 0.0 if at_zero <= k else float(viol_values[k])
        in_set = values > delta
        learned = values > 0.0
    volume = scenarios.domain_volume
    return VerificationReport(
        mode=scenarios.mode, delta=delta, n_samples=n_samples, beta=beta, epsilon=epsilon,
        max_violations=k, violations_at_zero=at_zero, violations_at_delta=int(np.sum(in_set & fails)),
        learned_fraction=float(np.mean(learned)), verified_fraction=float(np.mean(in_set)),
        rollout_success_fraction=float(np.mean(~fails)), domain_volume=volume,
        verified_volume=float(np.mean(in_set)) * volume, t0=scenarios.t0, dt=scenarios.dt, seed=scenarios.seed,
        wall_time_s=scenarios.wall_time_s, box_lo=tuple(scenarios.box_lo), box_hi=tuple(scenarios.box_hi))


def verify(vf: NeuralValueFunction, dynamics: ControlAffineDynamics, n_samples: int = 100_000, *,
           beta: float = 1e-10, epsilon: float = 1e-3, t0: float = 0.0, dt: float | None = None, seed: int = 0,
           batch_size: int = 8192, box=None) -> VerificationReport:
    """Verify the learned value function at time ``t0``: `sample_scenarios` then `certify`.

    Raises ValueError when ``n_samples`` is too small for (epsilon, beta) to be certified with
    even zero violations (before any rollout).
    """
    check_samples(n_samples, epsilon, beta)
    return certify(sample_scenarios(vf, dynamics, n_samples, t0=t0, dt=dt, seed=seed, batch_size=batch_size,
                                    box=box), epsilon, beta)


def impossible_values(vf: NeuralValueFunction, n_samples: int = 65536, *, t: float = 0.0, seed: int = 0,
                      batch_size: int = 16384) -> dict:
    """How much of the training box has a learned value that no value function of this l can have.

    Both modes' V(x, t) is an optimal min over tau of l(x(tau)) (`hjgym.dynamics.base`), so
    min l <= V(x, t) <= l(x) everywhere: a learned V below the smallest l (estimated as the
    smallest l at the ``n_samples`` uniform states of the training box, an upper bound of the
    true minimum, exact when it lies in the box) or above l(x) is wrong whatever the rollouts say.
    A free convergence check, with no rollout. Values within ``tolerance`` = 1e-4 x (the sampled
    range of l) of a bound count as on it.

    Returns the shares of the sampled box (``below_min_l``, ``above_l``), the share of the
    learned set ({V <= 0} for liveness, {V > 0} for safety) below min l
    (``learned_below_min_l``), ``min_l`` and ``n_samples``.
    """
    base = vf.with_level(0.0)
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(vf.lo, np.float64), np.asarray(vf.hi, np.float64)
    x = (lo + (hi - lo) * rng.uniform(size=(n_samples, vf.state_dim))).astype(np.float32)
    values, targets = [], []
    for start in range(0, n_samples, batch_size):
        chunk = jnp.asarray(x[start:start + batch_size])
        values.append(np.asarray(base.value(chunk, jnp.float32(t)), np.float64))
        targets.append(np.asarray(jax.vmap(vf.target)(chunk), np.float64))
    v, lx = np.concatenate(values), np.concatenate(targets)
    min_l = float(lx.min())
    tol = 1e-4 * max(float(lx.max()) - min_l, 1e-12)
    below, above = v < min_l - tol, v > lx + tol
    learned = v <= 0.0 if vf.mode == "liveness" else v > 0.0
    return {"below_min_l": float(np.mean(below)), "above_l": float(np.mean(above)),
            "learned_below_min_l": float(np.sum(below & learned) / max(int(np.sum(learned)), 1)),
            "min_l": min_l, "n_samples": int(n_samples), "t": float(t)}


@dataclass(frozen=True)
class ConditionalCertificate:
    """What `conditional_certificate` found: with confidence 1 - ``beta``, a state drawn uniformly
    from the set ({V <= delta} for liveness, {V > delta} for safety) inside the box violates with
    probability at most ``epsilon`` (conditional on lying in the set, unlike `certify`'s
    fraction of the whole box). ``delta`` is None when no set was certified within
    ``max_rounds``; ``set_fraction`` is the box's share in the final set (from the rejection
    sampling's acceptance rate)."""

    mode: str
    delta: float | None
    epsilon: float
    beta: float
    n_samples: int  # per round: ceil(log(beta) / log(1 - epsilon)), zero violations allowed
    rounds: int
    set_fraction: float
    violations_per_round: tuple[int, ...]
    box_lo: tuple[float, ...]
    box_hi: tuple[float, ...]
    seed: int
    wall_time_s: float

    def to_dict(self) -> dict:
        return asdict(self)


def conditional_certificate(vf: NeuralValueFunction, dynamics: ControlAffineDynamics, *, delta: float = 0.0,
                            epsilon: float = 1e-3, beta: float = 1e-16, t0: float = 0.0, dt: float | None = None,
                            seed: int = 0, box=None, max_rounds: int = 20, batch_size: int = 8192,
                            max_draws: int = 50_000_000) -> ConditionalCertificate:
    """The certificate of the DeepReach verification code (Lin and Bansal): draw
    N = ceil(log(beta) / log(1 - epsilon)) states uniformly inside the set at level ``delta``
    (rejection sampling in ``box``, by default the training box), roll each out under the
    induced policy and allow no violation. If some violate, the level moves past the worst
    violating value (liveness: just below the smallest violating V; safety: to the largest) and
    a fresh sample is drawn, up to ``max_rounds`` rounds. This is a statement conditional on the
    set (P[violation | x in set] <= epsilon), where `certify` bounds the box-wide share of
    violating states in the set; the two are reported side by side."""
    started = time.perf_counter()
    if not (0 < epsilon < 1 and 0 < beta < 1):
        raise ValueError(f"need 0 < epsilon, beta < 1; got epsilon={epsilon}, beta={beta}")
    n_req = math.ceil(math.log(beta) / math.log(1 - epsilon))
    base = vf.with_level(0.0)
    lo, hi = _box(vf, box)
    rng = np.random.default_rng(seed)
    liveness = vf.mode == "liveness"
    level, counts, fraction = float(delta), [], 0.0

    def result(certified: float | None) -> ConditionalCertificate:
        return ConditionalCertificate(vf.mode, certified, epsilon, beta, n_req, len(counts), fraction, tuple(counts),
                                      tuple(lo.tolist()), tuple(hi.tolist()), seed, time.perf_counter() - started)

    for _ in range(max_rounds):
        kept, kept_values, drawn, accepted = [], [], 0, 0
        while accepted < n_req:
            if drawn >= max_draws:  # the set is (nearly) empty
                fraction = accepted / max(drawn, 1)
                return result(None)
            x = (lo + (hi - lo) * rng.uniform(size=(batch_size, vf.state_dim))).astype(np.float32)
            v = np.asarray(base.value(jnp.asarray(x), jnp.float32(t0)), np.float64)
            ok = v <= level if liveness else v > level
            drawn += batch_size
            accepted += int(ok.sum())
            kept.append(x[ok])
            kept_values.append(v[ok])
        fraction = accepted / drawn
        states, values = np.concatenate(kept)[:n_req], np.concatenate(kept_values)[:n_req]
        costs = rollout_costs(base, dynamics, states, t0, dt, batch_size)
        fails = costs > 0.0 if liveness else costs <= 0.0
        counts.append(int(fails.sum()))
        if not fails.any():
            return result(level)
        if liveness:
            level = float(np.nextafter(np.float32(values[fails].min()), np.float32(-np.inf)))
        else:
            level = float(values[fails].max())
    return result(None)
