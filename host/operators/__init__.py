"""Operator input sources behind one interface (fingertips, optional hand frame, validity).

- `base`: OperatorSample, OperatorSource, is_stale/should_freeze, dict form.
- `scripted`: a pick-and-place operator with tremor and force-regulated squeeze.
- `qualisys`: Qualisys QTM through qtm-rt (6-DoF bodies and 3D markers).
- `zenoh_topic`: any tracker publishing on `<prefix>/operator/fingertips`.

The replay of a recording's /operator channel is `host.operators.replay` (it reads recordings,
which know the operators' sample schema).
"""

from host.operators.base import (
    HandPose,
    OperatorConfigError,
    OperatorError,
    OperatorPayloadError,
    OperatorSample,
    OperatorSource,
    SourceStats,
    default_finger_names,
    is_stale,
    sample_from_dict,
    sample_to_dict,
    should_freeze,
)

__all__ = [
    "HandPose",
    "OperatorConfigError",
    "OperatorError",
    "OperatorPayloadError",
    "OperatorSample",
    "OperatorSource",
    "SourceStats",
    "default_finger_names",
    "is_stale",
    "sample_from_dict",
    "sample_to_dict",
    "should_freeze",
]
