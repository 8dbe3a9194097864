"""JSON codecs for wire messages: encode a model, decode bytes into a model or a WireError.

Decoding never raises anything but WireError, whatever the bytes (deep nesting, NaN literals,
huge numbers, wrong types), so the ingest can turn every failure into a reject with a reason.
"""

from __future__ import annotations

import json
from typing import Any, TypeVar

from pydantic import ValidationError

from schemas.errors import WireError
from schemas.wire import MAX_PAYLOAD_BYTES, RejectReason, WireModel

M = TypeVar("M", bound=WireModel)


def encode(message: WireModel) -> bytes:
    return message.model_dump_json(by_alias=True, exclude_none=False).encode()


def _refuse_constant(name: str) -> Any:
    # json.loads accepts NaN / Infinity / -Infinity literals; the wire format does not.
    msg = f"non-finite literal {name}"
    raise WireError(RejectReason.NON_FINITE, msg)


def _as_u63(value: Any) -> int | None:
    if isinstance(value, int) and not isinstance(value, bool) and 0 <= value < 2**63:
        return value
    return None


def _json_type(value: Any) -> str:
    names = {bool: "boolean", int: "number", float: "number", str: "string", list: "array", dict: "object"}
    return "null" if value is None else names.get(type(value), type(value).__name__)


def _reason_of(err: dict[str, Any], data: dict[str, Any]) -> RejectReason:
    kind = err.get("type", "")
    loc = err.get("loc", ())
    if kind == "finite_number":
        return RejectReason.NON_FINITE
    if kind in ("greater_than_equal", "greater_than"):
        value = err.get("input")
        if isinstance(value, int | float) and value < 0:
            return RejectReason.NEGATIVE_VALUE
    if loc and loc[0] == "ranges_m" and kind in ("too_long", "too_short"):
        return RejectReason.WRONG_RANGE_COUNT
    if len(loc) == 2 and loc[0] == "ranges_m" and kind in ("less_than_equal", "less_than"):
        return RejectReason.RANGE_OUT_OF_LIMITS  # beyond the wire's 50 m, as beyond a sensor's max
    return RejectReason.INVALID_FIELD


def decode(payload: bytes, model: type[M], *, max_bytes: int = MAX_PAYLOAD_BYTES) -> M:
    """Decode one JSON message of the given schema; raise WireError naming the reason otherwise."""
    if len(payload) > max_bytes:
        msg = f"payload of {len(payload)} bytes exceeds {max_bytes}"
        raise WireError(RejectReason.OVERSIZED, msg)
    # Fast path for the common, valid message: pydantic-core parses and validates in one pass (a third of
    # the ingest's time per scan went to json.loads then model_validate). It accepts exactly what the
    # slow path below accepts when schema and version are present; anything it refuses, or a message
    # that leaves either to its default, takes the slow path, which names the reason.
    try:
        fast = model.model_validate_json(payload)
    except (ValidationError, ValueError, RecursionError):
        pass
    else:
        if "schema_" in fast.model_fields_set and "version" in fast.model_fields_set:
            return fast
    return decode_checked(payload, model)


def decode_checked(payload: bytes, model: type[M]) -> M:
    """``decode`` without its fast path (and without the size check): parse, then validate, naming the
    reason of a refusal. The fast path must agree with it (tests/fuzz/test_codec_fast_path.py)."""
    try:
        data = json.loads(payload, parse_constant=_refuse_constant)
    except WireError as exc:
        # Parse once more, tolerating the literal, only to tell the robot which scan was refused; the
        # first parse stopped at the literal, so the rest may still be malformed or too deep.
        try:
            loose = json.loads(payload, parse_constant=lambda _name: None)
        except (ValueError, RecursionError):
            raise exc from None
        if isinstance(loose, dict):
            exc.epoch, exc.seq = _as_u63(loose.get("epoch")), _as_u63(loose.get("seq"))
        raise
    except (ValueError, RecursionError, UnicodeDecodeError) as exc:
        msg = f"not JSON: {type(exc).__name__}: {str(exc)[:200]}"
        raise WireError(RejectReason.MALFORMED_JSON, msg) from None
    if not isinstance(data, dict):
        msg = f"top level must be an object, got {type(data).__name__}"
        raise WireError(RejectReason.MALFORMED_JSON, msg)
    epoch, seq = _as_u63(data.get("epoch")), _as_u63(data.get("seq"))
    expected = model.model_fields["schema_"].default
    if data.get("schema") != expected:
        got = "none (the field is missing)" if "schema" not in data else repr(str(data.get("schema"))[:80])
        msg = f"schema must be {expected!r}, got {got}"
        raise WireError(RejectReason.UNKNOWN_SCHEMA, msg, epoch=epoch, seq=seq)
    version = data.get("version")
    # 1.0 is the number 1 in JSON (and to the JSON Schema's const); "1" and true are not.
    if isinstance(version, bool) or not isinstance(version, int | float) or version != 1:
        shown = "missing" if "version" not in data else f"{json.dumps(version)[:20]} (a JSON {_json_type(version)})"
        msg = f"version {shown} of {expected} is not supported (supported: 1, a JSON integer)"
        raise WireError(RejectReason.UNSUPPORTED_VERSION, msg, epoch=epoch, seq=seq)
    data["version"] = 1
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        errors = exc.errors(include_url=False)
        first = errors[0]
        reason = _reason_of(dict(first), data)
        where = ".".join(str(p) for p in first.get("loc", ()))
        # Never echo the offending value: it may be huge or non-finite.
        msg = f"{where}: {first.get('msg', 'invalid')}"
        raise WireError(reason, msg, epoch=epoch, seq=seq) from None
