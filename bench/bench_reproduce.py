"""Full reproduction of [S1] Table 2 / Fig. 6 / Fig. 7 on the synthetic room (docs/algorithms.md §5.3-5.4).

8 seeds on G1 and G2, for each Case 3 ordering asked for (hard and soft by default). Prints per-case
medians and means against the paper's numbers (-99.1, -202.6, -117.1, -175.3; gap closure 0.83),
the median gap closure, the Case 3 > Case 2 and Case 3 > Case 4 counts, timing, and the targets:

- median gap closure >= 0.8 over the seeds, on G1 and on G2;
- Case 3 above Case 2 in every seed;
- Case 3 above Case 4 in most seeds (more than half).

The paper's room is not this one, so its absolute numbers are context, not targets.

    .venv/bin/python bench/bench_reproduce.py [--seeds 8] [--orderings hard soft] [--out DIR] [--json FILE]
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.reproduce.min1997 import (
    CASES,
    GEOMETRIES,
    ORDERINGS,
    PAPER_GAP_CLOSURE,
    PAPER_WM,
    CaseResult,
    Summary,
    format_table,
    reproduce,
    run_case,
    write_plots,
)

TARGET_GAP_CLOSURE = 0.8


def targets(summary: Summary) -> list[tuple[str, bool]]:
    out = []
    for g, s in summary.geometries.items():
        n = len(s.seeds)
        gap = s.median_gap_closure
        c32 = s.count_greater(3, 2) or 0
        c34 = s.count_greater(3, 4) or 0
        out.append((f"{g} median gap closure {gap:.2f} >= {TARGET_GAP_CLOSURE}", gap >= TARGET_GAP_CLOSURE))
        out.append((f"{g} Case 3 > Case 2 in every seed ({c32}/{n})", c32 == n))
        out.append((f"{g} Case 3 > Case 4 in most seeds ({c34}/{n})", 2 * c34 > n))
    return out


def paper_rows(summary: Summary) -> list[str]:
    rows = [f"{'':10}" + "".join(f"{f'case {c}':>10}" for c in CASES) + f"{'gap':>8}{'3>2':>6}{'3>4':>6}"]
    rows.append(f"{'paper':10}" + "".join(f"{PAPER_WM[c]:10.1f}" for c in CASES)
                + f"{PAPER_GAP_CLOSURE:8.2f}")  # fmt: skip
    for g, s in summary.geometries.items():
        n = len(s.seeds)
        rows.append(
            f"{g + ' median':10}" + "".join(f"{s.median(c):10.1f}" for c in CASES)
            + f"{s.median_gap_closure:8.2f}"
            + f"{f'{s.count_greater(3, 2)}/{n}':>6}{f'{s.count_greater(3, 4)}/{n}':>6}"
        )  # fmt: skip
        rows.append(f"{g + ' mean':10}" + "".join(f"{s.mean(c):10.1f}" for c in CASES))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--orderings", nargs="+", choices=ORDERINGS, default=["hard", "soft"])
    ap.add_argument("--out", type=Path, default=None, help="also write the PNG plots there")
    ap.add_argument("--json", type=Path, default=None, help="also write the summaries as JSON")
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    for case in CASES:  # compile (or load the numba cache) outside the timing
        run_case("G1", case, 0, ordering=args.orderings[0])
    warm = time.perf_counter() - t0
    print(f"warm-up (compile / cache load) {warm:.1f} s")

    all_ok = True
    dump: dict[str, object] = {}
    def progress(done: int, total: int, r: CaseResult) -> None:
        if done % 16 == 0 or done == total:
            print(f"  [{done}/{total}] last: {r.geometry} case {r.case} seed {r.seed} WM {r.wm:.1f}",
                  file=sys.stderr, flush=True)  # fmt: skip

    for ordering in args.orderings:
        summary = reproduce(args.seeds, GEOMETRIES, ordering, progress)
        per_run = {c: [r.elapsed_s for s in summary.geometries.values() for r in s.results[c]] for c in CASES}
        print(f"\n=== Case 3 ordering {ordering}: {args.seeds} seeds x {len(GEOMETRIES)} geometries "
              f"x 4 cases, {summary.timing_s:.1f} s ===")  # fmt: skip
        print(format_table(summary))
        print("\nagainst the paper (its room, not this one):")
        print("\n".join(paper_rows(summary)))
        means = ", ".join(f"case {c} {sum(v) / len(v):.3f}" for c, v in per_run.items())
        print(f"mean seconds per case run (simulation included when not cached): {means}")
        print("targets:")
        for what, ok in targets(summary):
            all_ok &= ok
            print(f"  [{'PASS' if ok else 'MISS'}] {what}")
        if args.out is not None:
            for p in write_plots(summary, args.out / ordering):
                print(f"wrote {p}")
        dump[ordering] = summary.to_json()
    if args.json is not None:
        args.json.write_text(json.dumps(dump, indent=2, allow_nan=False) + "\n")
    print(f"\nall targets met: {all_ok}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
