"""What a learned value function is computed for: dynamics, target, state domain, horizon, mode.

A `NeuralProblem` plays the role of the grid solver's (dynamics, grid, target, horizon, mode):
the domain box (``lo``, ``hi``) is where training samples states and what the network's inputs
are normalised by; the verification box (``verify_lo``, ``verify_hi``, by default the same box)
is where verification samples them: the states the problem is posed for (the paper's start
states). Training on a larger box lets the network see the parts of l that trajectories from
the verification box reach (the rocket's floor z = 0 lies below its z >= 10 start states). A
box is not a boundary: V is defined everywhere, but only trained and verified inside. Angle
components (the dynamics' ``angle_dims``) enter the network as (sin, cos), so V is exactly
periodic in them, as the grid solver's periodic dimensions are.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hjgym import _files as io
from hjgym.dynamics.base import MODES, ControlAffineDynamics
from hjgym.sets import TargetFunction

#: what the neural solver learns: its loss has no obstacle term
NEURAL_MODES = ("safety", "liveness")

__all__ = ["NeuralProblem"]


@dataclass(frozen=True)
class NeuralProblem:
    """A reachability problem for a neural value function.

    Attributes:
        name: a short name (file names, progress bars).
        dynamics: the `ControlAffineDynamics` (the same object the filters and envs use).
        target: l(x), a `TargetFunction` (an equinox module, so it enters the fingerprint).
        lo, hi: the training box; for angle dims use (-pi, pi).
        horizon: T; V(x, T) = l(x).
        mode: ``"safety"`` or ``"liveness"`` (the sign conventions of `hjgym.dynamics.base`).
        angle_dims: periodic components; defaults to ``dynamics.angle_dims``.
        verify_lo, verify_hi: the verification box, inside the training box (None: the training
            box itself).
    """

    name: str
    dynamics: ControlAffineDynamics
    target: TargetFunction
    lo: tuple[float, ...]
    hi: tuple[float, ...]
    horizon: float
    mode: str
    angle_dims: tuple[int, ...] | None = field(default=None)
    verify_lo: tuple[float, ...] | None = None
    verify_hi: tuple[float, ...] | None = None

    def __post_init__(self):
        lo = tuple(float(v) for v in self.lo)
        hi = tuple(float(v) for v in self.hi)
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)
        if (self.verify_lo is None) != (self.verify_hi is None):
            raise ValueError(f"{self.name}: give both verify_lo and verify_hi, or neither")
        if self.verify_lo is not None:
            vlo, vhi = tuple(float(v) for v in self.verify_lo), tuple(float(v) for v in self.verify_hi)
            object.__setattr__(self, "verify_lo", vlo)
            object.__setattr__(self, "verify_hi", vhi)
            if len(vlo) != len(lo) or len(vhi) != len(hi) or not all(
                    a <= c < d <= b for a, b, c, d in zip(lo, hi, vlo, vhi, strict=True)):
                raise ValueError(f"{self.name}: the verification box lo={vlo}, hi={vhi} must be a nonempty box "
                                 f"inside the training box lo={lo}, hi={hi}")
        if self.angle_dims is None:
            object.__setattr__(self, "angle_dims", tuple(self.dynamics.angle_dims))
        n = self.dynamics.state_dim
        if len(lo) != n or len(hi) != n:
            raise ValueError(f"{self.name}: domain lo/hi need {n} entries; got {len(lo)}, {len(hi)}")
        if not all(a < b for a, b in zip(lo, hi, strict=True)):
            raise ValueError(f"{self.name}: domain needs lo < hi; got lo={lo}, hi={hi}")
        if self.mode not in NEURAL_MODES:
            raise ValueError(f"unknown mode {self.mode!r} for a neural problem; expected one of {NEURAL_MODES} "
                             f"(reach-avoid, of the modes {MODES}, has the grid solver only)")
        if not (math.isfinite(self.horizon) and self.horizon > 0):
            raise ValueError(f"horizon must be a positive number of seconds; got {self.horizon}")
        if any(not 0 <= d < n for d in self.angle_dims):
            raise ValueError(f"angle_dims {self.angle_dims} out of range for a {n}D state")

    @property
    def state_dim(self) -> int:
        return self.dynamics.state_dim

    @property
    def verification_box(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(lo, hi) of the box that verification samples: ``verify_lo/hi``, else the training box."""
        if self.verify_lo is None:
            return self.lo, self.hi
        return self.verify_lo, self.verify_hi

    def volume(self) -> float:
        """The training box's volume (the product of its side lengths)."""
        return float(np.prod(np.subtract(self.hi, self.lo)))

    def describe(self) -> dict:
        """A JSON-able description for fingerprints: every number that changes what training
        computes (not the verification box: verifying elsewhere does not change the network)."""
        return {
            "dynamics": io.describe_pytree(self.dynamics),
            "target": io.describe_pytree(self.target),
            "lo": list(self.lo),
            "hi": list(self.hi),
            "horizon": float(self.horizon),
            "mode": self.mode,
            "angle_dims": list(self.angle_dims),
        }
