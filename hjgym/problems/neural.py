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

    l(x) = max(|y| - 20, z - 20, -z); DeepReach's domain y in [-150, 150], z in [10, 150],
    theta in [-pi, pi], y', z' in [-200, 200], theta' in [-10, 10].
    """
    return NeuralProblem(
        "rocket", Rocket6D(), ROCKET_LAYOUT.pad_target(),
        lo=(-150.0, 10.0, -math.pi, -200.0, -200.0, -10.0), hi=(150.0, 150.0, math.pi, 200.0, 200.0, 10.0),
        horizon=1.0, mode="liveness")


def dubins_disk(speed: float = 0.6, turn_rate: float = 1.1, radius: float = 0.25,
                horizon: float = 1.0) -> NeuralProblem:
    """A Dubins car avoiding a disk at the origin (DeepReach's Dubins3D avoid case, its numbers:
    speed 0.6, turn rate 1.1, radius 0.25, T = 1 s) on x, y in [-1, 1]; safety."""
    return NeuralProblem(
        "dubins_disk", Dubins3D(speed=speed, control_set=Box.symmetric(turn_rate)),
        Sphere((0.0, 0.0), radius, dims=(0, 1)), lo=(-1.0, -1.0, -math.pi), hi=(1.0, 1.0, math.pi),
        horizon=horizon, mode="safety")


#: the shipped rocket network's settings (see leaderboards/rocket/verification.md): 3 x 256, the
#: backward pass's width x width matmuls in bfloat16 (trains as well as float32 here; 2.4x the
#: float32 PyTorch loop's speed on an AMX CPU with one CPU device per core: bench/RESULTS.md; on
#: a CPU without bfloat16 matrix units pass backward_precision="float32", a run of its own
#: fingerprint); 3 x 512 on this schedule verified worse. The value scale is pinned to the float
#: that the shipped run computed (`auto_value_scale` before it rounded): the checkpoint's name, a
#: fingerprint that includes it, then does not depend on the CPU's rounding of a mean
ROCKET_CONFIG = TrainConfig(width=256, depth=3, batch_size=16384, learning_rate=1e-4, pretrain_steps=200,
                            curriculum_steps=2600, steps=3600, seed=0, backward_precision="bfloat16",
                            value_scale=99.99797821044922)

#: a small Dubins run: trains in minutes on a CPU
DUBINS_DISK_CONFIG = TrainConfig(width=64, depth=3, batch_size=4096, steps=3000, pretrain_steps=100,
                                 curriculum_steps=2000, learning_rate=1e-4, backward_precision="auto")

#: the run each one's ``hjgym train-value`` starts from (its options change single fields)
TRAIN_CONFIGS = {"rocket": ROCKET_CONFIG, "dubins_disk": DUBINS_DISK_CONFIG}
