"""services/runtime/heap.py: a started server freezes what start-up built and spaces collections out, and
garbage made later is still collected. Run in a child interpreter: the settings are process-wide."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

CHILD = r"""
import gc, json, weakref
from services.runtime.heap import THRESHOLDS, settle_heap

class Node:
    pass

def cycle():
    a, b = Node(), Node()
    a.other, b.other = b, a
    return weakref.ref(a)

kept = [Node() for _ in range(1000)]  # start-up state: survives, frozen
before = gc.get_freeze_count()
start_up_garbage = cycle()  # a cycle left by start-up: the first collection frees it
settle_heap()
frozen = gc.get_freeze_count()
later = cycle()  # made after start-up: not frozen, so an ordinary collection frees it
gc.collect()
print(json.dumps({"thresholds": list(gc.get_threshold()), "expected": list(THRESHOLDS), "before": before,
                  "frozen": frozen, "start_up_garbage_freed": start_up_garbage() is None,
                  "later_freed": later() is None, "kept": len(kept)}))
"""


def test_settle_heap_freezes_start_up_and_still_collects_later_cycles() -> None:
    out = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, check=True, timeout=60,
                         cwd=ROOT)
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["thresholds"] == got["expected"]
    assert got["expected"][0] > 700  # spaced out from Python's default
    assert got["before"] == 0
    assert got["frozen"] >= 1000  # at least the start-up objects of the child
    assert got["start_up_garbage_freed"]
    assert got["later_freed"]
