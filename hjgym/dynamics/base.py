"""Control- and disturbance-affine dynamics x' = f1(x) + f2(x) u + f3(x) d (paper, section IV-A).

A system is an equinox module: its parameters are array leaves, so changing a speed or a bound
does not recompile anything that takes the system as an argument, and systems can be vmapped
over their parameters. One object feeds the grid solver, the neural loss, the filters and the
environments' integrators.

Sign conventions (the paper's section III): both problems solve the HJI-VI
``min{D_t V + H(x, grad V), l(x) - V} = 0`` with ``V(x, T) = l(x)``.

* ``mode="safety"``: the control maximises and the disturbance minimises, ``H = max_u min_d p . f``;
  the BRT {V <= 0} is unsafe.
* ``mode="liveness"``: the control minimises and the disturbance maximises, ``H = min_u max_d p . f``;
  the BRT {V <= 0} is where the target can still be reached.
* ``mode="reach_avoid"``: the Hamiltonian of liveness, with an obstacle o that the VI keeps V above
  (``V >= -o``, `hjgym.reach.grid.solver`): {V <= 0} is where the target can be reached without
  entering the obstacle {o <= 0}.
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp

from hjgym._modes import MODES, mode_sign
from hjgym.sets import InputSet

__all__ = ["MODES", "ControlAffineDynamics", "mode_sign", "param", "rk4_step"]



def rk4_step(f, x, h):
    """One classical Runge-Kutta step of ``h`` seconds for x' = f(x), the inputs held (a zero-order
    hold): ``f`` closes over u (and d). The one RK4 of the project -- the environments, the
    sampled-data filters, the MPC rollouts and the scenario verification all step with it."""
    k1 = f(x)
    k2 = f(x + (0.5 * h) * k1)
    k3 = f(x + (0.5 * h) * k2)
    k4 = f(x + h * k3)
    return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def param(default=None):
    """A float32 array field: a parameter that is data, not a compile-time constant."""
    kwargs = {} if default is None else {"default": default}
    return eqx.field(converter=lambda v: jnp.asarray(v, dtype=jnp.float32), **kwargs)


class ControlAffineDynamics(eqx.Module):
    """Abstract base: implement `drift`, `control_matrix` and, with a disturbance, `disturbance_matrix`.

    Subclasses declare ``state_names`` (a class variable) and the fields ``control_set`` and
    ``disturbance_set`` (``None`` when there is no disturbance).
    """

    control_set: eqx.AbstractVar[InputSet]
    disturbance_set: eqx.AbstractVar[InputSet | None]
    state_names: ClassVar[tuple[str, ...]] = ()
    #: the unit of each state component, for axis labels (``"m"``, ``"rad"``, ``"m/s"``); empty: unitless
    state_units: ClassVar[tuple[str, ...]] = ()
    #: what a state component means where its name does not say (for figure captions)
    state_notes: ClassVar[dict[int, str]] = {}
    #: indices of angle components (periodic with period 2 pi), used by default grids and envs
    angle_dims: ClassVar[tuple[int, ...]] = ()

    # ---- the model -------------------------------------------------------------------------
    def drift(self, x) -> jnp.ndarray:
        """f1(x), shape (n,)."""
        raise NotImplementedError

    def control_matrix(self, x) -> jnp.ndarray:
        """f2(x), shape (n, m)."""
        raise NotImplementedError

    def disturbance_matrix(self, x) -> jnp.ndarray:
        """f3(x), shape (n, k); systems without a disturbance need not implement it."""
        return jnp.zeros((self.state_dim, 0), dtype=jnp.float32)

    def axis_label(self, i: int) -> str:
        """``"name [unit]"`` of state component ``i`` (``"x2"`` when unnamed)."""
        name = self.state_names[i] if i < len(self.state_names) else f"x{i}"
        unit = self.state_units[i] if i < len(self.state_units) else ""
        return f"{name} [{unit}]" if unit else name

    # ---- sizes -----------------------------------------------------------------------------
    @property
    def state_dim(self) -> int:
        return len(self.state_names)

    @property
    def control_dim(self) -> int:
        return self.control_set.dim

    @property
    def disturbance_dim(self) -> int:
        return 0 if self.disturbance_set is None else self.disturbance_set.dim

    # ---- derived quantities ----------------------------------------------------------------
    def __call__(self, x, u, d=None) -> jnp.ndarray:
        """x' = f1(x) + f2(x) u + f3(x) d (d = 0 when omitted)."""
        x = jnp.asarray(x)
        xdot = self.drift(x) + self.control_matrix(x) @ jnp.asarray(u)
        if d is not None and self.disturbance_dim:
            xdot = xdot + self.disturbance_matrix(x) @ jnp.asarray(d)
        return xdot

    def optimal_control(self, x, p, mode: str) -> jnp.ndarray:
        """The control of the Hamiltonian: argmax (safety) or argmin (liveness) of p . f2(x) u."""
        beta = jnp.asarray(p) @ self.control_matrix(x)
        return self.control_set.argmax(mode_sign(mode) * beta)

    def optimal_disturbance(self, x, p, mode: str) -> jnp.ndarray:
        """d*: argmin (safety) or argmax (liveness) of p . f3(x) d; an empty array without one."""
        sign = mode_sign(mode)
        if self.disturbance_set is None:
            return jnp.zeros((0,), dtype=jnp.float32)
        gamma = jnp.asarray(p) @ self.disturbance_matrix(x)
        return self.disturbance_set.argmax(-sign * gamma)

    def hamiltonian(self, x, p, mode: str) -> jnp.ndarray:
        """H(x, p): max_u min_d p . f (safety) or min_u max_d p . f (liveness)."""
        s = mode_sign(mode)
        p = jnp.asarray(p)
        h = p @ self.drift(x) + s * self.control_set.support(s * (p @ self.control_matrix(x)))
        if self.disturbance_set is not None:
            h = h - s * self.disturbance_set.support(-s * (p @ self.disturbance_matrix(x)))
        return h

    def dissipation_bound(self, x) -> jnp.ndarray:
        """Per state component, a bound on |dH/dp_i| at x (for Lax-Friedrichs dissipation).

        ``|f1(x)| + |f2(x)| m_u + |f3(x)| m_d`` with m the largest input magnitudes, the bound of
        ToolboxLS (eq. 25 of its manual) that hj_reachability uses too.
        """
        bound = jnp.abs(self.drift(x)) + jnp.abs(self.control_matrix(x)) @ self.control_set.max_magnitudes()
        if self.disturbance_set is not None:
            bound = bound + jnp.abs(self.disturbance_matrix(x)) @ self.disturbance_set.max_magnitudes()
        return bound

