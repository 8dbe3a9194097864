"""decode()'s fast path (pydantic-core parsing and validating in one pass) against the checked path it
short-cuts (json.loads, the schema and version checks, model_validate): on every payload both accept the
same message or both refuse; where the fast path accepts, the checked path gives the equal model."""

from __future__ import annotations

import json

import pytest
from hypothesis import given
from hypothesis import strategies as st

from schemas.codec import decode, decode_checked
from schemas.errors import WireError
from schemas.wire import MAX_PAYLOAD_BYTES, Scan, WireModel
from tests.fuzz.hostile import dumps
from tests.fuzz.test_wire_fuzz import FUZZ, MODELS, hostile_payloads, valid_config, valid_scan


def _outcome(fn: object, payload: bytes, model: type[WireModel]) -> tuple[str, object]:
    try:
        return "ok", fn(payload, model)  # type: ignore[operator]
    except WireError as exc:
        return "refused", exc.reason


def _agree(payload: bytes, model: type[WireModel]) -> None:
    if len(payload) > MAX_PAYLOAD_BYTES:
        return  # refused as oversized before either path
    fast, checked = _outcome(decode, payload, model), _outcome(decode_checked, payload, model)
    assert fast == checked, (payload[:300], fast, checked)


@FUZZ
@given(payload=hostile_payloads(), model=st.sampled_from(MODELS))
def test_fast_path_agrees_with_the_checked_decoder_on_hostile_json(payload: bytes, model: type[WireModel]) -> None:
    _agree(payload, model)


@FUZZ
@given(payload=st.binary(max_size=256), model=st.sampled_from(MODELS))
def test_fast_path_agrees_on_arbitrary_bytes(payload: bytes, model: type[WireModel]) -> None:
    _agree(payload, model)


@pytest.mark.parametrize("edit", [
    lambda m: m.pop("schema"),  # left to its default: the checked path refuses it
    lambda m: m.pop("version"),
    lambda m: m.update(seq=1.0),  # a float where an int belongs
    lambda m: m.update(seq=True),
    lambda m: m.update(ranges_m=tuple(m["ranges_m"])),
    lambda m: m["odom"].update(x_m="1.0"),
    lambda m: m.update(stamp_ns=2**70),
    lambda m: m.update(extra=1),
])
def test_fast_path_agrees_on_edge_cases(edit: object) -> None:
    msg = valid_scan()
    edit(msg)  # type: ignore[operator]
    _agree(dumps(msg), Scan)
    # Duplicate keys (the last wins in both parsers) and a NaN literal.
    _agree(json.dumps(valid_scan())[:-1].encode() + b', "seq": 7}', Scan)
    _agree(json.dumps(valid_scan()).replace('"x_m": 0.0', '"x_m": NaN').encode(), Scan)
    assert decode(dumps(valid_config()), MODELS[1]) == decode_checked(dumps(valid_config()), MODELS[1])
