"""The ingest's release log (services/ingest/node.py): numbering, trimming behind a compaction, pickling."""

from __future__ import annotations

import pickle

from services.ingest.node import ReleaseLog, _Stub


def _items(jseqs: list[int], config: bytes = b"{}") -> list[tuple[_Stub, bytes, bytes]]:
    return [(_Stub(j, "r1"), config, b"") for j in jseqs]


def test_trim_drops_entries_behind_the_compaction_and_keeps_the_numbers() -> None:
    log = ReleaseLog()
    assert log.append("a", _items([2, 4, 6])) == 0
    assert log.append("b", _items([3, 5])) == 0
    assert log.append("a", _items([7, 9], b'{"x": 1}')) == 3
    assert log.counts() == {"a": 5, "b": 2} and log.retained() == 7
    assert log.trim(5) == 4  # a: 2, 4; b: 3, 5
    assert log.counts() == {"a": 5, "b": 2} and log.retained() == 3
    assert log.jseq_at("a", 1) is None and log.jseq_at("a", 2) == 6 and log.jseq_at("a", 4) == 9
    assert log.page("a", 0, 10) is None  # asks for trimmed entries
    assert log.page("a", 2, 2) == [(6, b"{}"), (7, b'{"x": 1}')]
    assert log.page("b", 2, 10) == [] and log.page("nope", 0, 10) == []
    assert log.append("a", _items([11])) == 5  # numbering goes on after the trim
    again = pickle.loads(pickle.dumps(log))
    assert again.counts() == log.counts() and again.page("a", 4, 5) == [(9, b'{"x": 1}'), (11, b"{}")]
    assert again.append("b", _items([12], b'{"x": 1}')) == 2  # the config index survives pickling
    assert log.trim(5) == 0
