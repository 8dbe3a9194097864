"""The garbage collector of a long-running server process: what start-up built is frozen, and collections are
spaced out (docs/performance.md, "Garbage collection").

Python's cyclic collector runs its youngest generation every 700 net container allocations, and each
older generation after ten of the one below. A scan makes some tens of containers on its way from the
wire to the map (the decoded message, its lists, the observation, the arrays' wrappers), so at 2,000
scans/s the collector ran some 50 times a second. A full collection visits every tracked object: the
modules, the compiled kernels' dispatchers, the schemas, the replayed journal state and every scan queued
under load, and took 75 ms at a time. Almost all of that is freed by reference counting anyway; the
cyclic collector is needed only for rare cycles.
"""

from __future__ import annotations

import gc

# Generation 0 every 20,000 net allocations (some 10 ms of visiting at a time), generation 1 after 50 of
# those, generation 2 after 100 of generation 1 (and, as always, only once a quarter of the long-lived
# objects are new). Measured with bench/bench_e2e.py at 2,000 scans/s: collections took 0.13 s in 10 s
# against 0.63 s with Python's (700, 10, 10), and no pause was longer than 10 ms against 75 ms.
THRESHOLDS = (20_000, 50, 100)


def settle_heap() -> None:
    """Call once a server process has started (kernels loaded, journal replayed): collect what start-up left,
    move every surviving object to the permanent generation (gc.freeze: later collections do not visit
    them) and set THRESHOLDS. Idempotent; objects made later are collected as usual."""
    gc.collect()
    gc.freeze()
    gc.set_threshold(*THRESHOLDS)
