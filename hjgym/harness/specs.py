"""What a harness row is made of: nominal-controller and filter specs, resolved from names or
import paths (``package.module:attr``), so anyone's controller or filter can enter a board.

Specs are small frozen dataclasses of plain values: they pickle to worker processes, serialise
to JSON and are fingerprinted into the row keys. No import path is imported until
`NominalSpec.build` or `FilterSpec.build` runs (in the worker); the filter names come from
`hjgym.filters`, the one table of them.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import json
import math
import re
from dataclasses import dataclass
from typing import Any

from hjgym.controllers import ZeroController, as_controller
from hjgym.filters import ALIASES, FILTER_PARAMS

__all__ = ["FilterSpec", "NominalSpec", "SpecError", "load_object"]

_IMPORT_PATH = re.compile(r"^[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)*:[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)*$")

#: nominal names the harness knows without hjgym.baselines
BUILTIN_NOMINALS = ("zero",)

#: the names people write for the filters (hjgym.filters.FILTER_PARAMS): the filters' own aliases, and
#: two of the harness for the unfiltered nominal
FILTER_ALIASES = {**ALIASES, "mpc": "none", "nominal": "none"}
SHORT_NAMES = {"none": "none", "reach": "pi*", "least_restrictive": "LR", "smooth_least_restrictive": "SLR",
               "smooth_blending": "SB", "cbf": "CBF"}
_PARAM_SYMBOLS = {"epsilon": "eps", "gamma": "gamma", "gain": "gain", "order": "order", "equality": "eq"}


class SpecError(ValueError):
    """A nominal or filter spec that names nothing usable (the message says what is valid)."""


def is_import_path(name: str) -> bool:
    return isinstance(name, str) and ":" in name


def load_object(path: str):
    """The object named by ``"package.module:attr"`` (``attr`` may be dotted: ``mod:Class.method``)."""
    if not isinstance(path, str) or not _IMPORT_PATH.match(path):
        raise SpecError(f"{path!r} is not an import path; write it as 'package.module:attribute'")
    module_name, attr = path.split(":")
    try:
        obj = importlib.import_module(module_name)
    except ImportError as exc:
        raise SpecError(f"cannot import module {module_name!r} of {path!r}: {exc}") from exc
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise SpecError(f"module {module_name!r} has no attribute {attr!r} (from {path!r})") from None
    return obj


def _plain(value, what: str):
    """A JSON value (numbers, strings, bools, None, lists, dicts) or a SpecError."""
    if isinstance(value, float) and not math.isfinite(value):
        raise SpecError(f"{what} must be finite; got {value}")
    try:
        return json.loads(json.dumps(value, allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise SpecError(f"{what} must be plain JSON values (numbers, strings, lists); got {value!r}") from exc


#: filter parameters for which None is a value, not "the default": ``step=None`` is the paper's
#: continuous-time filter, ``level=None`` level 0 (the wrapper's defaults are both ``"auto"``)
_NONE_IS_A_VALUE = ("step", "level")


def _frozen_params(params: dict | None, what: str, keep_none: tuple[str, ...] = ()) -> tuple[tuple[str, Any], ...]:
    params = {k: v for k, v in (params or {}).items() if v is not None or k in keep_none}
    return tuple(sorted((str(k), _plain(v, f"{what} parameter {k!r}")) for k, v in params.items()))


def _format_param(k, v) -> str:
    if k == "step" and v is None:
        return "continuous"
    return f"{_PARAM_SYMBOLS.get(k, k)}={f'{v:g}' if isinstance(v, float) else v}"


@dataclass(frozen=True)
class FilterSpec:
    """A filter by name (``make_filter``'s names, aliases such as ``"lr"`` or ``"pi*"`` accepted)
    or by import path, with its parameters. Import paths name a `hjgym.filters.Filter` instance, a
    `Filter` subclass (built from the environment's dynamics, value function and mode plus the
    parameters), or a factory ``factory(env, **params) -> Filter`` (``env`` the unwrapped
    environment).

    A built-in filter runs as `SafetyFilterWrapper` builds it from the same parameters: with no
    ``step`` or ``level``, the sampled-data filter at the environment's control step and the safe
    level (the safe default); ``step=None`` (JSON ``null``) is the paper's continuous-time filter at
    level 0, as the boards that reproduce the paper name it."""

    name: str
    params: tuple[tuple[str, Any], ...] = ()

    @classmethod
    def make(cls, name: str = "none", params: dict | None = None, **kwargs) -> FilterSpec:
        """Validated: an unknown name or parameter raises a `SpecError` listing the valid ones."""
        if isinstance(name, FilterSpec):
            if params or kwargs:
                raise SpecError("filter parameters go into the FilterSpec, not next to it")
            return name
        if not isinstance(name, str) or not name:
            raise SpecError(f"a filter is a name or an import path; got {name!r}")
        merged = {**(params or {}), **kwargs}
        if is_import_path(name):
            if not _IMPORT_PATH.match(name):
                raise SpecError(f"{name!r} is not an import path; write it as 'package.module:attribute'")
            return cls(name, _frozen_params(merged, f"filter {name!r}"))
        key = FILTER_ALIASES.get(name.lower(), name.lower())
        if key not in FILTER_PARAMS:
            raise SpecError(f"unknown filter {name!r}; expected one of {sorted(FILTER_PARAMS)} "
                            f"(aliases {sorted(FILTER_ALIASES)}) or an import path 'package.module:attribute'")
        frozen = _frozen_params(merged, f"filter {key!r}", _NONE_IS_A_VALUE)
        unknown = sorted({k for k, _ in frozen} - set(FILTER_PARAMS[key]))
        if unknown:
            raise SpecError(f"filter {key!r} takes parameters {list(FILTER_PARAMS[key])}; got unexpected {unknown}")
        return cls(key, frozen)

    @classmethod
    def from_dict(cls, data: dict | str) -> FilterSpec:
        if isinstance(data, str):
            return cls.make(data)
        return cls.make(data["name"], data.get("params") or {})

    def to_dict(self) -> dict:
        return {"name": self.name, "params": dict(self.params)}

    @property
    def kwargs(self) -> dict:
        return dict(self.params)

    @property
    def is_builtin(self) -> bool:
        return not is_import_path(self.name)

    @property
    def needs_value_function(self) -> bool:
        """Built-in filters other than ``none`` and ``cbf`` need V; user filters are assumed to."""
        return not (self.is_builtin and self.name in ("none", "cbf"))

    @property
    def label(self) -> str:
        """Short, as in the paper's figures: ``SB gamma=2``, ``LR eps=0.05``, ``pi*``."""
        base = SHORT_NAMES.get(self.name, self.name)
        extra = " ".join(_format_param(k, v) for k, v in self.params)
        return f"{base} {extra}".strip()

    def resolve(self):
        """For an import path, the imported object (raises a `SpecError` if it cannot be found)."""
        return load_object(self.name) if not self.is_builtin else None

    def wrap(self, env, **wrapper_kwargs):
        """``env`` inside a `SafetyFilterWrapper` running this filter."""
        from hjgym.wrappers import SafetyFilterWrapper

        if self.is_builtin:
            # the wrapper's defaults wherever the spec is silent: the sampled-data filter at the
            # environment's step and the safe level; the paper's continuous-time filters are
            # ``step=None`` (and ``level=None`` or 0 for a sampled filter at level 0)
            return SafetyFilterWrapper(env, filter=self.name, **self.kwargs, **wrapper_kwargs)
        return SafetyFilterWrapper(env, filter=self._build_user_filter(env.unwrapped), **wrapper_kwargs)

    def _build_user_filter(self, base):
        from hjgym.filters import Filter

        obj = self.resolve()
        if isinstance(obj, Filter):
            if self.params:
                raise SpecError(f"{self.name!r} is a filter object; parameters {self.kwargs} cannot apply to it")
            return obj
        if isinstance(obj, type) and issubclass(obj, Filter):
            names = {f.name for f in dataclasses.fields(obj)}
            given = {"dynamics": base.dynamics}
            if "value_function" in names:
                given["value_function"] = base.value_function()
            if "mode" in names:
                given["mode"] = base.reach_mode
            if "target" in names:
                given["target"] = base.target_function
            flt = obj(**given, **self.kwargs)
        elif inspect.isfunction(obj):
            flt = obj(base, **self.kwargs)
        else:
            raise SpecError(f"{self.name!r} is neither a Filter, a Filter class nor a factory function(env, **params); "
                            "it was not called")
        if not isinstance(flt, Filter):
            raise SpecError(f"{self.name!r} returned {type(flt).__name__}, not a hjgym.filters.Filter")
        return flt


@dataclass(frozen=True)
class NominalSpec:
    """A nominal controller: ``"default"`` or ``"mpc"`` (the environment's paper nominal,
    `hjgym.baselines.default_nominal`), ``"zero"`` (the centre of the action space), another name
    of `hjgym.baselines.make_controller` (``"mppi"``, ``"shooting"``, ``"agent"`` with
    ``path=...``, ...), or an import path.

    An import path names a controller object (anything with ``__call__(obs) -> action``, or a
    model with SB3's ``predict``), a class or a factory function: a class or function with a
    parameter named ``env`` is called as ``attr(env=env, **kwargs)`` (``env`` the environment),
    another class as ``attr(**kwargs)``. A controller's ``reset(seed=...)``, if any, runs before
    every episode.
    """

    name: str = "default"
    kwargs: tuple[tuple[str, Any], ...] = ()

    @classmethod
    def make(cls, name: str = "default", kwargs: dict | None = None, **more) -> NominalSpec:
        if isinstance(name, NominalSpec):
            if kwargs or more:
                raise SpecError("controller arguments go into the NominalSpec, not next to it")
            return name
        if not isinstance(name, str) or not name:
            raise SpecError(f"a nominal controller is a name or an import path; got {name!r}")
        if is_import_path(name) and not _IMPORT_PATH.match(name):
            raise SpecError(f"{name!r} is not an import path; write it as 'package.module:attribute'")
        return cls(name, _frozen_params({**(kwargs or {}), **more}, f"nominal {name!r}"))

    @classmethod
    def from_dict(cls, data: dict | str) -> NominalSpec:
        if isinstance(data, str):
            return cls.make(data)
        return cls.make(data["name"], data.get("kwargs") or {})

    def to_dict(self) -> dict:
        return {"name": self.name, "kwargs": dict(self.kwargs)}

    @property
    def label(self) -> str:
        if is_import_path(self.name):
            return self.name.split(":")[1].split(".")[-1]
        return "MPC" if self.name in ("mpc", "default") else self.name

    def resolve(self):
        return load_object(self.name) if is_import_path(self.name) else None

    def build(self, env):
        """The controller for ``env`` (see the class docstring)."""
        kw = dict(self.kwargs)
        if is_import_path(self.name):
            return _as_controller(_construct(self.resolve(), env, kw, self.name), self.name)
        if self.name == "zero":
            if kw:
                raise SpecError(f"the zero controller takes no arguments; got {sorted(kw)}")
            return ZeroController(env.action_space)
        try:
            from hjgym import baselines
        except ImportError as exc:
            raise SpecError(f"nominal {self.name!r} needs hjgym.baselines, which cannot be imported ({exc}); use "
                            f"one of {BUILTIN_NOMINALS} or an import path") from exc
        name = "mpc" if self.name == "default" else self.name
        try:
            made = baselines.make_controller(name, env, **kw)
        except ValueError as exc:
            raise SpecError(f"nominal {self.name!r}: {exc}") from exc
        return _as_controller(made, self.name)


def _takes_env(obj) -> bool:
    try:
        return "env" in inspect.signature(obj).parameters
    except (TypeError, ValueError):
        return False


def _is_controller_class(cls) -> bool:
    """A class whose instances are controllers: it (not only ``object``) defines ``__call__``, or
    it has SB3's ``predict``."""
    return any("__call__" in vars(k) or "predict" in vars(k) for k in cls.__mro__ if k is not object)


def _construct(obj, env, kwargs, path):
    if isinstance(obj, type) and not _is_controller_class(obj):
        # checked before the call: constructing an arbitrary class (a file handler, say) can act
        raise SpecError(f"{path!r} is a class whose instances are not controllers (it defines neither __call__ "
                        "nor predict); it was not constructed")
    if isinstance(obj, type) or (inspect.isfunction(obj) and _takes_env(obj)):
        try:
            return obj(env=env, **kwargs) if _takes_env(obj) else obj(**kwargs)
        except TypeError as exc:
            raise SpecError(f"cannot construct {path!r} with {sorted(kwargs)}: {exc}") from exc
    if kwargs:
        raise SpecError(f"{path!r} is a controller object; arguments {sorted(kwargs)} cannot apply to it")
    return obj


def _as_controller(obj, name):
    """`hjgym.controllers.as_controller`, its TypeError as a SpecError that names the spec."""
    try:
        return as_controller(obj)
    except TypeError as exc:
        raise SpecError(f"{name!r} gave {exc}") from exc
