"""Copy a ``magician-bench`` results file without the runs a change to the refusal patches can alter.

Patches depend on the refused moves only, and the bench is deterministic from its seed: a run in
which no drone was refused the same move twice plans exactly as before under the wall rule of
``service/collision.py`` (``WALL_REACH``), so only the others need to run again. This writes the
rest into a new folder; ``magician-bench`` with the same arguments and ``--out`` that folder then
reruns the dropped runs alone::

    python bench/stale_runs.py runs/bench_geo/results.jsonl --out runs/bench_geo_wall
    magician-bench ... --out runs/bench_geo_wall

A superset is safe (a dropped run that the rule leaves alone comes out the same); it prints what
it dropped.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path


def repeats_a_refusal(row: dict) -> bool:
    """A drone run refused the same move (by label) at least twice."""
    if row.get("robot", "drone") != "drone":
        return False  # a wheeled robot's refusals stay spots
    refused = Counter(a for a in row.get("actions", []) if a.startswith("refused:"))
    return any(n >= 2 for n in refused.values())


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", type=Path, help="a results.jsonl of magician-bench")
    parser.add_argument("--out", type=Path, required=True, help="new folder for the kept runs (must not hold results)")
    args = parser.parse_args(argv)
    target = args.out / "results.jsonl"
    if target.exists():
        raise SystemExit(f"stale_runs: {target} exists; choose a new folder")
    kept, dropped = [], []
    for line in args.results.read_text().splitlines():
        row = json.loads(line)
        (dropped if repeats_a_refusal(row) else kept).append(line)
        if dropped and dropped[-1] is line:
            print(f"drop {row['scene']} {row['strategy']} start {row['start']} {row.get('settings', {})}")
    args.out.mkdir(parents=True, exist_ok=True)
    target.write_text("".join(f"{line}\n" for line in kept))
    print(f"kept {len(kept)}, dropped {len(dropped)} -> {target}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
