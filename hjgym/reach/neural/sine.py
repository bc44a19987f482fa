"""sin and cos of float32 arrays as plain arithmetic, so that XLA vectorises them.

The implementation lives in `hjgym._math` (shared with the sampling MPC's rollouts); this module
re-exports it for the sine networks. See `hjgym._math.sincos` for the method and its accuracy.
"""

from __future__ import annotations

from hjgym._math import sincos

__all__ = ["sincos"]
