"""The shared engine of hjgym's environments: a batched simulation core and its integrator.

A `Core` simulates ``num_envs`` copies of one system on arrays of shape ``(num_envs, ...)``; a
single environment (`hjgym.envs.single.HJEnv`) drives a core of one and a native vector environment
(`hjgym.envs.vector.HJVectorEnv`) a core of N, so both step the same code. The integrator is a
zero-order-hold RK4 of the core's Dynamics object -- the one that the solver, the value function
and the filters use (`rk4_stepper`). Its compilation is shared by every core of the same kind: the
arrays of the Dynamics and of the summary are arguments, not constants (`hjgym.envs.compiled`), so
a new environment of the same system, even with other parameter values, compiles nothing. Every
core holds one random generator per environment, so environment ``i`` of a vector environment
seeded with ``s`` draws exactly what a single environment seeded with ``s + i`` draws.
"""

from __future__ import annotations

import math
import numbers

import numpy as np

from hjgym.envs.compiled import batched_summary, episode_rules, rk4_stepper

__all__ = ["INFO_KEYS", "ActionCheck", "Core", "check_action", "summary_vector", "wrap_angles"]

INFO_KEYS = ("signed_distance", "cost", "is_success", "collision", "out_of_arena")


def wrap_angles(states: np.ndarray, dims) -> np.ndarray:
    """Wrap the angle components ``dims`` of ``states`` (..., n) into [-pi, pi), as float32."""
    out = np.array(states, dtype=np.float32)
    if dims:
        a = out[..., list(dims)].astype(np.float64)
        w = np.mod(a + math.pi, 2 * math.pi) - math.pi
        w = w.astype(np.float32)
        w[w >= np.float32(math.pi)] = -np.float32(math.pi)
        out[..., list(dims)] = w
    return out


class ActionCheck:
    """Validates actions against the bounds [low, high] for a batch shape (see `check_action`)."""

    def __init__(self, low: np.ndarray, high: np.ndarray, batch: tuple[int, ...] = (), tolerance: float = 1e-6):
        self.low, self.high = np.asarray(low, np.float32), np.asarray(high, np.float32)
        slack = tolerance * np.maximum(self.high - self.low, 1.0)
        self._lo, self._hi = self.low - slack, self.high + slack
        self.shape = (*batch, *self.low.shape)
        self.size = int(np.prod(self.shape))

    def __call__(self, action) -> np.ndarray:
        try:
            a = np.asarray(action, dtype=np.float32)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"action {action!r} is not an array of real numbers") from exc
        if a.shape != self.shape:
            # only singleton axes may differ ((1, m) or a scalar for one control): a transposed
            # batch, (m, n) for (n, m), has the right size and would silently mix the actions up
            if [d for d in a.shape if d != 1] != [d for d in self.shape if d != 1]:
                raise ValueError(f"action {action!r} has shape {a.shape}; expected {self.shape}")
            a = a.reshape(self.shape)
        if not ((a >= self._lo).all() and (a <= self._hi).all()):  # also fails for NaN
            if not np.isfinite(a).all():
                raise ValueError(f"action {action!r} contains NaN or inf")
            raise ValueError(f"action {action!r} lies outside the action space [{self.low}, {self.high}]")
        return np.minimum(np.maximum(a, self.low), self.high)


def check_action(action, low, high, batch: tuple[int, ...] = (), tolerance: float = 1e-6) -> np.ndarray:
    """The action as float32 of shape ``(*batch, m)``, or a ValueError that names the bad value.

    Nothing is clipped beyond float round-off (``tolerance`` times the range): an action outside
    the bounds, NaN or inf is an error (stable-baselines3 clips Box actions itself).
    """
    return ActionCheck(low, high, batch, tolerance)(action)


def summary_vector(l_value, success, collision, outside, reward_rate):
    """The five numbers a core's ``summary`` returns, as one float32 JAX vector."""
    import jax.numpy as jnp

    return jnp.stack([jnp.asarray(v, jnp.float32) for v in (l_value, success, collision, outside, reward_rate)])


class Core:
    """Abstract batched simulator. Subclasses set the system and implement the marked hooks.

    Attributes set by ``_setup``: ``dynamics``, ``target_function``, ``reach_mode``, ``summary``,
    ``dt`` (the environment step), ``substeps``, ``horizon`` (seconds), ``obs_low``/``obs_high``
    and ``states`` (num_envs, n), the true states.

    ``summary`` is what the compiled step reports besides x': a pytree (an equinox Module) called
    as ``summary(x, u)`` on one state after a step and the action, in JAX, returning the
    `summary_vector` of l(x), success, collision, out-of-arena (as 0/1) and the reward rate (the
    reward is ``dt`` times it). It is a pytree rather than a method of the core so that its arrays
    (a target function's centres, say) are passed to the shared compiled function at each call
    and its static rest (a layout) keys that function's cache; it must not hold the core.
    """

    problem_name: str = ""
    value_grid: tuple[int, ...] | None = None
    value_progress: bool = True
    #: what the filter's model does not capture of this core's motion (None: the core integrates its
    #: Dynamics object itself, or the Dynamics' disturbance bound covers the difference); the filter
    #: wrappers warn that their safe level does not cover it
    model_mismatch: str | None = None
    #: the boards' trajectory figures: the arena's plan view is taller than wide (the Dubins rooms)
    plan_tall: bool = False
    #: the constraint is liveness (the rocket's): the cost is 1 on the step an episode ends without
    #: success, not on a collision (`episode_rules`)
    unfinished_is_cost: bool = False

    @classmethod
    def draw_plan(cls, ax) -> tuple[tuple[int, int], list]:
        """Draw the arena on matplotlib axes for plots of trajectories (the boards' figures), as
        this environment's frames draw it (`hjgym.envs.rendering`); return the state indices on
        the plot's x and y axes and legend handles naming what was drawn. The default draws
        nothing and plots the first two states."""
        ax.set_xlabel("x0")
        ax.set_ylabel("x1")
        return (0, 1), []

    def _setup(self, num_envs: int, dynamics, target_function, reach_mode: str, summary, dt: float, substeps: int,
               horizon: float | None, obs_low, obs_high, *, terminate_on_collision: bool = True,
               violation_penalty: float = 0.0, value_function=None, integrator: bool = True):
        if isinstance(dt, bool) or not isinstance(dt, numbers.Real) or not 0 < dt < math.inf:
            raise ValueError(f"dt must be a positive finite number of seconds; got {dt!r}")
        if isinstance(substeps, bool) or not isinstance(substeps, numbers.Integral) or substeps < 1:
            raise ValueError(f"substeps must be a positive integer; got {substeps!r}")
        if horizon is not None and not (isinstance(horizon, numbers.Real) and 0 < horizon < math.inf):
            raise ValueError(f"horizon must be a positive finite number of seconds or None; got {horizon!r}")
        if not (isinstance(violation_penalty, numbers.Real) and math.isfinite(violation_penalty)
                and violation_penalty >= 0):
            raise ValueError(f"violation_penalty must be a finite number >= 0; got {violation_penalty!r}")
        self.num_envs = int(num_envs)
        self.dynamics, self.target_function, self.reach_mode = dynamics, target_function, reach_mode
        self.summary = summary
        self.dt, self.substeps, self.horizon = float(dt), int(substeps), horizon
        self.horizon_steps = None if horizon is None else max(1, int(math.ceil(horizon / dt - 1e-9)))
        self.obs_low = np.asarray(obs_low, np.float32)
        self.obs_high = np.asarray(obs_high, np.float32)
        self.action_low = np.asarray(dynamics.control_set.lo, np.float32)
        self.action_high = np.asarray(dynamics.control_set.hi, np.float32)
        self.angle_dims = tuple(dynamics.angle_dims)
        self.terminate_on_collision = bool(terminate_on_collision)
        self.violation_penalty = float(violation_penalty)
        self._vf = value_function
        n = dynamics.state_dim
        self.states = np.zeros((self.num_envs, n), np.float32)
        self._no_disturbance = np.zeros((self.num_envs, dynamics.disturbance_dim), np.float32)
        self._no_action = np.zeros((self.num_envs, dynamics.control_dim), np.float32)
        self._step = rk4_stepper(dynamics, self.dt / self.substeps, self.substeps, summary) if integrator else None
        self._summary_fn = batched_summary(summary)

    # ---- hooks -------------------------------------------------------------------------------
    def functional_parts(self) -> dict:
        """What `functional` needs beyond the core's own settings, in JAX: ``start`` (a callable
        of a key giving a start state, `sample_start`'s distribution), and optionally
        ``clearance`` (the l(x) standing in for `ground_truth`), ``disturbance`` and ``wind``
        (`disturbances`) and ``value_function`` (an adversarial disturbance's)."""
        raise NotImplementedError(f"{type(self).__name__} has no pure JAX form: it runs on the Python path only")

    def functional(self):
        """This environment as a pure JAX `hjgym.envs.functional.FunctionalEnv` (jit-, vmap- and
        scan-able), with the same dynamics, summary, step, horizon and cost."""
        import jax.numpy as jnp

        from hjgym.envs.functional import FunctionalEnv

        parts = dict(self.functional_parts())
        return FunctionalEnv(
            dynamics=self.dynamics, summary=self.summary, start=parts.pop("start"),
            obs_low=jnp.asarray(self.obs_low), obs_high=jnp.asarray(self.obs_high),
            violation_penalty=jnp.float32(self.violation_penalty), wind=jnp.float32(parts.pop("wind", 0.0)),
            dt=self.dt, substeps=self.substeps, horizon_steps=self.horizon_steps,
            terminate_on_collision=self.terminate_on_collision, unfinished_is_cost=self.unfinished_is_cost,
            reach_mode=self.reach_mode, **parts)

    def sample_start(self, rng: np.random.Generator) -> np.ndarray:
        """A start state (n,) drawn with ``rng``."""
        raise NotImplementedError

    def render(self, state: np.ndarray, path: np.ndarray, time: float, row: int = 0) -> np.ndarray:
        """The picture of row ``row`` at ``state`` after ``path``, at ``time`` (an RGB array)."""
        raise NotImplementedError

    def disturbances(self, rngs, active: np.ndarray) -> np.ndarray:
        """d for this step (N, k), held over the step; none by default."""
        return self._no_disturbance

    def integrate(self, actions: np.ndarray, d: np.ndarray, active: np.ndarray) -> np.ndarray:
        """[x', summary] (N, n + 5) from the current states (rows not ``active`` are discarded)."""
        return np.asarray(self._step(self.states, actions, d))

    def ground_truth(self, l_values: np.ndarray, collision: np.ndarray):
        """Replace l(x) and the collision flags by a simulator's own (pymunk in the Dubins world)."""
        return l_values, collision

    def value_function(self):
        """The value function given to the constructor, else solved (or loaded from the cache)
        through `hjgym.problems.value_function` on first use, on ``self.value_grid``."""
        if self._vf is None:
            from hjgym.problems import value_function

            self._vf = value_function(self.problem_name, grid_shape=self.value_grid, progress=self.value_progress,
                                      out_of_domain="clamp")
        return self._vf

    @property
    def cached_value_function(self):
        """The value function if already at hand (never triggers a solve; for rendering)."""
        return self._vf

    def model_states(self) -> np.ndarray:
        """The states (N, n) in the coordinates of ``dynamics`` (what the filter wrappers read): the
        true states, unless the core's motion is the model's only after a change of coordinates."""
        return self.states

    def observe(self, rngs, rows: np.ndarray | None = None) -> np.ndarray:
        """The observations (N, n) after updating ``rows`` (a bool mask; all when None): the true
        states, clipped into the observation space (which only bites at the last step of an
        episode that leaves the arena). Noisy cores draw noise for ``rows`` only."""
        return np.minimum(np.maximum(self.states, self.obs_low), self.obs_high)

    # ---- shared machinery ----------------------------------------------------------------------
    def _check_start(self, x) -> None:
        """A start state given to ``reset`` lies inside the observation box (the arena; angles are
        wrapped, not checked): outside it the clearances and observations would be wrong."""
        x = np.asarray(x, np.float64).reshape(-1)
        if x.shape != (self.dynamics.state_dim,) or not np.all(np.isfinite(x)):
            return  # set_state names the problem
        names = self.dynamics.state_names
        for d in range(len(x)):
            lo, hi = float(self.obs_low[d]), float(self.obs_high[d])
            slack = 1e-6 * max(hi - lo, 1.0)
            if d not in self.angle_dims and not lo - slack <= x[d] <= hi + slack:
                raise ValueError(f"start state {x.tolist()} lies outside the arena: {names[d]} = {x[d]:g} is not in "
                                 f"[{lo:g}, {hi:g}]")

    def set_state(self, i: int, x) -> None:
        x = np.asarray(x, np.float64).reshape(-1)
        if x.shape != (self.dynamics.state_dim,) or not np.all(np.isfinite(x)):
            raise ValueError(f"state {x.tolist()} must be {self.dynamics.state_dim} finite numbers "
                             f"({', '.join(self.dynamics.state_names)})")
        self.states[i] = wrap_angles(x, self.angle_dims)

    def _outcome(self, s: np.ndarray, steps: np.ndarray) -> dict[str, np.ndarray]:
        """The step's record from the summary rows ``s`` (N, 5) after it: the ground truth's
        signed distance and collisions, and `episode_rules`."""
        l_values, collision = self.ground_truth(s[:, 0].astype(np.float64), s[:, 2] > 0.5)
        outside = s[:, 3] > 0.5
        rules = episode_rules(np, collision, s[:, 1] > 0.5, outside, s[:, 4].astype(np.float64), steps, dt=self.dt,
                              horizon_steps=self.horizon_steps, terminate_on_collision=self.terminate_on_collision,
                              unfinished_is_cost=self.unfinished_is_cost, violation_penalty=self.violation_penalty)
        return dict(signed_distance=l_values, collision=collision, out_of_arena=outside, **rules)

    def transition(self, actions, rngs, active: np.ndarray, steps: np.ndarray) -> dict[str, np.ndarray]:
        """One step of the ``active`` rows; ``steps`` counts steps taken after it. Arrays (N,)."""
        out = self.integrate(actions, self.disturbances(rngs, active), active)
        n = self.states.shape[1]
        if active.all():
            self.states[:] = out[:, :n]
        else:
            self.states[active] = out[active, :n]
        return self._outcome(out[:, n:], steps)

    def reset_rows(self, rows: np.ndarray, rngs, states=None) -> dict[str, np.ndarray]:
        """Start the ``rows`` (bool mask) from ``states`` (n,) or (N, n), else from `sample_start`."""
        given = None if states is None else np.asarray(states, np.float64)
        for i in np.flatnonzero(rows):
            if given is None:
                x = self.sample_start(rngs[i])
            else:
                x = given if given.ndim == 1 else given[i]
                self._check_start(x)
            self.set_state(i, x)
        data = self._outcome(np.asarray(self._summary_fn(self.states, self._no_action)), np.zeros(self.num_envs, int))
        data["cost"] = np.zeros(self.num_envs)
        return data
