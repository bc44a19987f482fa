"""Gymnasium wrappers: the safety filter for single and vector environments."""

from hjgym.wrappers.protocol import FilterableEnv, FilterSource, resolve_source
from hjgym.wrappers.safety_filter import SafetyFilterWrapper, VectorSafetyFilterWrapper, validate_action

__all__ = ["FilterSource", "FilterableEnv", "SafetyFilterWrapper", "VectorSafetyFilterWrapper", "resolve_source",
           "validate_action"]
