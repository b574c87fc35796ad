"""The fault-combination matrix of issue 12: every pair of faults, overlapping, at several points of a
short simulated sweep, on real processes (agent + host recorder on loopback Zenoh, multicast scouting
off; a TCP relay that cuts the link; the recorder's disk a small tmpfs that fills up; the agent's wall
clock through libfaketime). Prints one row per scenario: fault pair, point (steps done when the first
fault began), outcome, frames expected / recorded / duplicated, rig safe, seconds; exits 1 if any row
failed. Needs root (mount) and libfaketime (apt-get install faketime).

    PYTHONPATH=$PWD python bench/fault_matrix.py                 # every pair at points 1, 3 and 6
    PYTHONPATH=$PWD python bench/fault_matrix.py --points 2 --only kill_agent
"""

from __future__ import annotations

import argparse
import itertools
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.faults.harness import FAULTS, LAST_POINT, VIEWS, FaultSetupError, Outcome, run_scenario  # noqa: E402


def pairs(only: list[str] | None) -> list[tuple[str, str]]:
    out = list(itertools.combinations(FAULTS, 2))
    return [p for p in out if not only or set(p) & set(only)]


def row(o: Outcome) -> str:
    verdict = "ok" if o.ok else "FAIL"
    pair = " + ".join(o.pair)
    outcome = "; ".join([o.outcome, *o.problems])
    return (
        f"| {pair:<36} | {o.point:>5} | {outcome[:48]:<48} | {o.expected:>3} | {o.recorded:>3} | "
        f"{o.duplicated:>3} | {'yes' if o.safe else 'NO':<4} | {o.seconds:>6.1f} | {verdict:<4} |"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=int, nargs="+", default=[1, 3, 6], help=f"steps done (of {VIEWS})")
    ap.add_argument("--only", nargs="+", choices=FAULTS, help="pairs containing one of these faults")
    ap.add_argument("--timeout", type=float, default=120.0, help="per scenario, seconds")
    args = ap.parse_args(argv)
    late = [p for p in args.points if not 1 <= p <= LAST_POINT]
    if late:  # a spool with room for two frames fills only if three steps are left to capture
        ap.error(f"--points must be within 1..{LAST_POINT} (enough steps must be left for the spool to fill)")
    header = (
        f"| {'fault pair':<36} | point | {'outcome':<48} | exp | rec | dup | safe | {'s':>6} |      |\n"
        f"|{'-' * 38}|-------|{'-' * 50}|-----|-----|-----|------|--------|------|"
    )
    print(header, flush=True)
    results: list[Outcome] = []
    t0 = time.monotonic()
    for pair in pairs(args.only):
        for point in args.points:
            with tempfile.TemporaryDirectory(prefix="faultmatrix-") as tmp:
                try:
                    o = run_scenario(Path(tmp), pair, point, timeout=args.timeout)
                except FaultSetupError as exc:
                    print(f"| {' + '.join(pair):<36} | {point:>5} | skipped: {exc}", flush=True)
                    continue
            results.append(o)
            print(row(o), flush=True)
    failed = [o for o in results if not o.ok]
    frames = sum(o.expected for o in results)
    print(
        f"\n{len(results)} scenarios, {len(results) - len(failed)} passed, {len(failed)} failed; "
        f"frames expected {frames}, recorded {sum(o.recorded for o in results)}, "
        f"duplicated {sum(o.duplicated for o in results)}; {time.monotonic() - t0:.0f} s"
    )
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
