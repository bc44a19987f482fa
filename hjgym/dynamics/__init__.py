"""Control- and disturbance-affine dynamics (pure JAX)."""

from hjgym.dynamics.base import MODES, ControlAffineDynamics, mode_sign, param, rk4_step
from hjgym.dynamics.systems import Blimp4D, Dubins3D, Rocket6D

__all__ = ["MODES", "Blimp4D", "ControlAffineDynamics", "Dubins3D", "Rocket6D", "mode_sign", "param", "rk4_step"]
