"""``python -m clients.sim.reallike [--seeds N]``: each scenario's shares of readings by source, per seed."""

from __future__ import annotations

import argparse
import time

from clients.sim.reallike.scenarios import SCENARIOS, run_scenario
from clients.sim.sonar_kernels import SOURCE_NAMES


def main(argv: list[str] | None = None) -> int:
    """Print, per scenario and seed, the scans, the build time and the share of readings by source."""
    ap = argparse.ArgumentParser(prog="python -m clients.sim.reallike", description=main.__doc__)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--scenario", choices=SCENARIOS, action="append", help="default: all")
    args = ap.parse_args(argv)
    print("scenario       seed  scans   time_s  " + "  ".join(f"{n:>13}" for n in SOURCE_NAMES))
    for name in args.scenario or SCENARIOS:
        for seed in range(args.seeds):
            t0 = time.perf_counter()
            result = run_scenario(name, seed)
            took = time.perf_counter() - t0
            shares = result.shares()
            cells = "  ".join(f"{100 * shares[n]:12.1f}%" for n in SOURCE_NAMES)
            print(f"{name:<14} {seed:>4}  {len(result.run.scans):>5}  {took:7.2f}  {cells}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
