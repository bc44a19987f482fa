"""Safety stress runs: many filtered episodes on a vector environment under nominals that try to
make the filter fail, and what came of them (bench/safety_stress.py, tests/harness/test_safety_stress.py).

`stress_cell` runs ``episodes`` episodes on a native vector environment (next-step autoreset;
copy ``i`` runs its share of them) through `hjgym.wrappers.VectorSafetyFilterWrapper` and returns
a `StressResult`: violating episodes (any step of cost > 0: l <= 0, or pymunk's clearance <= 0 on
the Dubins cars, at a step's end), the smallest signed distance, the filter's step and level, the
intervention rate and the success rate. The nominals (`NOMINALS`, vectorised, from the
observation) are ``random`` (uniform, new every step), ``greedy`` (straight for the goal, ignoring
the obstacles) and ``seek`` (straight for the nearest obstacle's centre).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["NOMINALS", "SYSTEMS", "StressNominal", "StressResult", "stress_cell"]

NOMINALS = ("random", "greedy", "seek")


def _wrap_angle(a):
    return np.mod(a + math.pi, 2 * math.pi) - math.pi


#: the systems `StressNominal` drives
SYSTEMS = ("dubins", "dubins_moving", "blimp")


class StressNominal:
    """A vectorised nominal for the Dubins cars (state (x, y, phi)) and the blimps (x, y, z, theta),
    read from the layouts of `hjgym.problems`; among moving disks (``"dubins_moving"``) the disks'
    centres come from the observation, after the state and the time."""

    def __init__(self, kind: str, system: str, space, rng: np.random.Generator):
        from hjgym.problems import BLIMP_LAYOUT, DUBINS_LAYOUT, MOVING_DISKS_LAYOUT

        if kind not in NOMINALS:
            raise ValueError(f"unknown stress nominal {kind!r}; expected one of {NOMINALS}")
        if system not in SYSTEMS:
            raise ValueError(f"unknown system {system!r}; expected one of {SYSTEMS}")
        self.kind, self.space, self.rng, self.blimp = kind, space, rng, system == "blimp"
        self.moving = system == "dubins_moving"
        if self.blimp:
            self.goal = np.asarray(BLIMP_LAYOUT.goal)
            self.obstacles = np.asarray([s[:3] for s in BLIMP_LAYOUT.spheres])
        elif self.moving:
            self.goal = np.asarray(MOVING_DISKS_LAYOUT.goal)
            self.obstacles = None
        else:
            self.goal = np.asarray(DUBINS_LAYOUT.goal)
            boxes = [((x0 + x1) / 2, (y0 + y1) / 2) for x0, y0, x1, y1 in DUBINS_LAYOUT.boxes]
            self.obstacles = np.asarray([c[:2] for c in DUBINS_LAYOUT.circles] + boxes)

    def _towards(self, obs, point):
        if self.blimp:  # dx = v cos theta, dy = v sin theta, dz = u1, dtheta = u2
            d = point - obs[:, :3]
            heading = np.arctan2(d[:, 1], d[:, 0])
            u = np.stack([2.0 * d[:, 2], 4.0 * _wrap_angle(heading - obs[:, 3])], axis=1)
        else:  # dx = V sin phi, dy = V cos phi, dphi = u
            d = point - obs[:, :2]
            u = 3.0 * _wrap_angle(np.arctan2(d[:, 0], d[:, 1]) - obs[:, 2])[:, None]
        return np.clip(u, self.space.low, self.space.high).astype(np.float32)

    def __call__(self, obs):
        if self.kind == "random":
            return self.rng.uniform(self.space.low, self.space.high, (obs.shape[0], *self.space.shape)).astype(
                np.float32)
        if self.kind == "greedy":
            return self._towards(obs, self.goal[None])
        if self.moving:  # (x, y, phi, t, then each disk's centre): the disks where they are now
            centres = obs[:, 4:].reshape(len(obs), -1, 2)
            nearest = np.argmin(np.linalg.norm(obs[:, None, :2] - centres, axis=-1), axis=1)
            return self._towards(obs, centres[np.arange(len(obs)), nearest])
        p = obs[:, : self.obstacles.shape[1]]
        nearest = np.argmin(np.linalg.norm(p[:, None] - self.obstacles[None], axis=-1), axis=1)
        return self._towards(obs, self.obstacles[nearest])


@dataclass(frozen=True)
class StressResult:
    episodes: int
    violating: int
    min_signed_distance: float
    step: float | None
    level: float | None
    intervention_rate: float
    success_rate: float
    steps: int
    seconds: float

    def to_dict(self) -> dict:
        return asdict(self)


def stress_cell(venv, filter: str, nominal, episodes: int, *, seed: int = 0, **filter_params) -> StressResult:
    """``episodes`` episodes of ``nominal`` through ``filter`` (a name, with ``filter_params`` for
    the wrapper: none means its defaults) on the native vector environment ``venv``. ``nominal`` is
    one of `NOMINALS` or a callable from the observations (N, n) to the actions (N, m), e.g. a
    trained agent (`hjgym.baselines.load_agent`)."""
    from hjgym.wrappers import VectorSafetyFilterWrapper

    n = venv.num_envs
    wrapped = VectorSafetyFilterWrapper(venv, filter, report_time=False, **filter_params)
    if callable(nominal):
        policy = nominal
    else:
        problem = getattr(getattr(venv.unwrapped, "core", None), "problem_name", "")
        system = "blimp" if problem.startswith("blimp") else "dubins_moving" if problem == "dubins_moving" else "dubins"
        policy = StressNominal(nominal, system, venv.single_action_space, np.random.default_rng(seed))
    quota = np.full(n, episodes // n) + (np.arange(n) < episodes % n)
    done = np.zeros(n, int)
    violated, succeeded = np.zeros(n, bool), np.zeros(n, bool)
    n_viol = n_succ = steps = interventions = 0
    min_sd = math.inf
    obs, _ = wrapped.reset(seed=seed)
    pending = np.zeros(n, bool)  # next-step autoreset: these rows' next step is a reset
    started = time.perf_counter()
    while np.any(done < quota):
        obs, _, term, trunc, info = wrapped.step(policy(obs))
        live = ~pending & (done < quota)
        sd = np.asarray(info["signed_distance"], float)
        violated |= live & ((sd <= 0) | np.asarray(info["collision"], bool) | (np.asarray(info["cost"]) > 0))
        succeeded |= live & np.asarray(info["is_success"], bool)
        if live.any():
            min_sd = min(min_sd, float(sd[live].min()))
            steps += int(live.sum())
            interventions += int(np.asarray(info["safety_filter"]["intervened"])[live].sum())
        ended = live & (term | trunc)
        n_viol += int(violated[ended].sum())
        n_succ += int(succeeded[ended].sum())
        done += ended
        violated[ended] = succeeded[ended] = False
        pending = term | trunc
    report = info["safety_filter"]  # the wrapper's step and level, as plain floats (or None)
    return StressResult(episodes=int(quota.sum()), violating=n_viol, min_signed_distance=min_sd,
                        step=report["step"], level=report["level"],
                        intervention_rate=interventions / max(1, steps), success_rate=n_succ / max(1, int(quota.sum())),
                        steps=steps, seconds=time.perf_counter() - started)
