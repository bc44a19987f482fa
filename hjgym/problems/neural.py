"""The neural problems: the paper's rocket and a Dubins car avoiding a disk, each with the
`TrainConfig` that ``hjgym train-value NAME`` starts from."""

from __future__ import annotations

import math

from hjgym.dynamics import Dubins3D, Rocket6D
from hjgym.problems.layouts import ROCKET_LAYOUT
from hjgym.reach.neural.config import TrainConfig
from hjgym.reach.neural.problem import NeuralProblem
from hjgym.sets import Box, Sphere

__all__ = ["DUBINS_DISK_CONFIG", "ROCKET_CONFIG", "TRAIN_CONFIGS", "dubins_disk", "rocket"]


def rocket() -> NeuralProblem:
    """The paper's rocket landing (its section IV): reach the pad |y| < 20, 0 < z < 20 within 1 s.

    l(x) = max(|y| - 20, z - 20, -z). Verified on DeepReach's domain, the paper's start states:
    y in [-150, 150], z in [10, 150], theta in [-pi, pi], y', z' in [-200, 200], theta' in
    [-10, 10]; trained on the same box reaching down to z = -100, so that the floor branch -z of l,
    which trajectories from z >= 10 cross when they miss the pad, is inside what the network learns
    (trained on z >= 10 alone it learned a pad that can be flown through from below).
    """
    paper_lo = (-150.0, 10.0, -math.pi, -200.0, -200.0, -10.0)
    hi = (150.0, 150.0, math.pi, 200.0, 200.0, 10.0)
    return NeuralProblem(
        "rocket", Rocket6D(), ROCKET_LAYOUT.pad_target(),
        lo=(-150.0, -100.0, -math.pi, -200.0, -200.0, -10.0), hi=hi, horizon=1.0, mode="liveness",
        verify_lo=paper_lo, verify_hi=hi)


def dubins_disk(speed: float = 0.6, turn_rate: float = 1.1, radius: float = 0.25,
                horizon: float = 1.0) -> NeuralProblem:
    """A Dubins car avoiding a disk at the origin (DeepReach's Dubins3D avoid case, its numbers:
    speed 0.6, turn rate 1.1, radius 0.25, T = 1 s) on x, y in [-1, 1]; safety."""
    return NeuralProblem(
        "dubins_disk", Dubins3D(speed=speed, control_set=Box.symmetric(turn_rate)),
        Sphere((0.0, 0.0), radius, dims=(0, 1)), lo=(-1.0, -1.0, -math.pi), hi=(1.0, 1.0, math.pi),
        horizon=horizon, mode="safety")


#: the shipped rocket network's settings (see leaderboards/rocket_verification/README.md): 3 x 256 sine
#: layers, batch 8,192, Adam at 1e-4 halved every 3,000 steps, a 4,000-step time curriculum after
#: 200 at t = T, 10,000 steps; the backward pass in float32 (the run was made on a CPU without
#: bfloat16 matrix units, where float32 is faster: bench/RESULTS.md). The value scale is pinned
#: (`auto_value_scale` of this training box), so the fingerprint, which names the checkpoint,
#: does not depend on a CPU's rounding of a mean
ROCKET_CONFIG = TrainConfig(width=256, depth=3, batch_size=8192, learning_rate=1e-4, lr_half_life=3000,
                            pretrain_steps=200, curriculum_steps=4000, steps=10000, seed=0,
                            backward_precision="float32", value_scale=99.6, checkpoint_every=250)

#: a small Dubins run: trains in minutes on a CPU
DUBINS_DISK_CONFIG = TrainConfig(width=64, depth=3, batch_size=4096, steps=3000, pretrain_steps=100,
                                 curriculum_steps=2000, learning_rate=1e-4, backward_precision="auto")

#: the run each one's ``hjgym train-value`` starts from (its options change single fields)
TRAIN_CONFIGS = {"rocket": ROCKET_CONFIG, "dubins_disk": DUBINS_DISK_CONFIG}
