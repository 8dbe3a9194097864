"""Hypothesis strategies shared by the fuzz tests: hostile numbers and JSON-ish values.

``hostile_floats`` are the values a broken or malicious robot sends: NaN, infinities, negatives,
huge and subnormal magnitudes, off-by-epsilon limits, and integers and booleans where floats belong.
"""

from __future__ import annotations

import json
import math
from typing import Any

from hypothesis import strategies as st

from schemas.keys import ID_PATTERN

NON_FINITE = (math.nan, math.inf, -math.inf)
EDGE_FLOATS = (-0.0, -1.0, -1e-300, 5e-324, -5e-324, 1e6, 1e6 + 1e-9, 50.0, 50.000000001, 1e15, 1e300,
               -1e300, 1.7976931348623157e308, -1.7976931348623157e308)

non_finite = st.sampled_from(NON_FINITE)
hostile_floats = st.one_of(
    non_finite,
    st.sampled_from(EDGE_FLOATS),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(2**80), max_value=2**80),
    st.booleans(),
)

_leaves = st.one_of(st.none(), st.booleans(), hostile_floats, st.text(max_size=12))
json_values = st.recursive(
    _leaves,
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=12,
)
robot_ids = st.from_regex(ID_PATTERN, fullmatch=True)


class Deep:
    """A placeholder for ``depth`` nested JSON arrays, spliced in by ``dumps`` (json.dumps would recurse)."""

    def __init__(self, depth: int) -> None:
        self.depth = depth


def dumps(obj: Any) -> bytes:
    """JSON with NaN / Infinity literals (json.dumps writes them) and Deep placeholders expanded."""
    deep: list[Deep] = []

    def default(value: Any) -> Any:
        if isinstance(value, Deep):
            deep.append(value)
            return f"@@deep{len(deep) - 1}@@"
        msg = f"cannot encode {type(value).__name__}"
        raise TypeError(msg)

    text = json.dumps(obj, allow_nan=True, default=default)
    for k, d in enumerate(deep):
        text = text.replace(f'"@@deep{k}@@"', "[" * d.depth + "]" * d.depth)
    return text.encode()


hostile_values = st.one_of(hostile_floats, json_values, st.integers(1, 100_000).map(Deep),
                           st.text(min_size=600, max_size=2000))
