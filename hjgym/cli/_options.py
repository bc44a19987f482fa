"""The command line's one parser for options given as ``KEY=VALUE`` or as a JSON object.

``hjgym evaluate --env-arg KEY=VALUE``, ``--nominal-arg``, ``--param`` and ``hjgym train
--env-kwargs``, ``--algo-kwargs`` all take either form and may be repeated; the dictionaries merge
left to right (a later key wins). A value is read as JSON where it is JSON (``2``, ``1e-3``,
``true``, ``null``, ``[41, 101, 61]``, ``{"a": 1}``) and kept as text otherwise (``mode=fast``).
"""

from __future__ import annotations

import argparse
import json

__all__ = ["MergeOptions", "option_type", "parse_option", "parse_value"]


def parse_value(text: str):
    """``text`` as a JSON value where it is one, else the text itself."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def parse_option(text: str) -> dict:
    """``'KEY=VALUE'`` -> ``{KEY: value}`` or ``'{"KEY": value, ...}'`` -> that dict.

    Raises a `ValueError` naming ``text`` when it is neither (no ``=``, an empty key, or a ``{``
    that does not start valid JSON)."""
    if not isinstance(text, str):
        raise ValueError(f"an option is a string KEY=VALUE or a JSON object; got {text!r}")
    stripped = text.strip()
    if stripped.startswith("{"):
        try:
            value = json.loads(stripped)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{text!r} is not a valid JSON object ({exc})") from None
        return value  # JSON text that starts with "{" is an object
    if "=" not in text:
        raise ValueError(f"expected KEY=VALUE or a JSON object like '{{\"seed\": 1}}'; got {text!r}")
    key, value = text.split("=", 1)
    key = key.strip()
    if not key:
        raise ValueError(f"empty key in {text!r}; expected KEY=VALUE")
    return {key: parse_value(value)}


def option_type(text: str) -> dict:
    """`parse_option` as an argparse ``type`` (its error becomes argparse's usage error)."""
    try:
        return parse_option(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


class MergeOptions(argparse.Action):
    """A repeatable option whose values (dicts from `option_type`) merge into one dict."""

    def __init__(self, option_strings, dest, default=None, type=option_type, **kwargs):  # noqa: A002
        super().__init__(option_strings, dest, default={} if default is None else default, type=type, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        merged = dict(getattr(namespace, self.dest, None) or {})  # never mutate the shared default
        merged.update(values)
        setattr(namespace, self.dest, merged)
