"""One bounded cache of jitted functions keyed by the static part of what they compute.

Environment cores (`hjgym.envs.compiled`) and filter wrappers (`hjgym.wrappers`) split their
pytrees once into arrays and a hashable static rest; the static rest keys this cache, and the
arrays are passed at every call. So objects of the same kind share one compilation while each
computes with its own values, and nothing is hashed per call.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable

__all__ = ["shared_jit"]

#: jitted functions by the static part of their computation (bounded: the oldest goes first)
_COMPILED: dict = {}
_MAX_COMPILED = 64


def shared_jit(key: Hashable, build: Callable[[], Callable]) -> Callable:
    """The function cached under ``key``, else ``build()`` (cached under it).

    A key that cannot be hashed (a static part with an unhashable field) gets a function of its
    own, uncached. Callers keep what this returns, so evicting an entry never affects one built.
    """
    try:
        fn = _COMPILED.get(key)
    except TypeError:
        return build()
    if fn is None:
        fn = build()
        if len(_COMPILED) >= _MAX_COMPILED:
            _COMPILED.pop(next(iter(_COMPILED)))
        _COMPILED[key] = fn
    return fn
