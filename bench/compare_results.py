"""Compare two ``magician-bench`` result files run by run: are the trajectories the same?

    magician-bench --suite quick --daemon-threads 1 --out runs/before    # on the earlier commit
    magician-bench --suite quick --daemon-threads 1 --out runs/after     # on this tree
    python bench/compare_results.py runs/before/results.jsonl runs/after/results.jsonl

Runs are matched by their key (scene and mesh hash, strategy, start, steps, seed, planner
settings). What a refactor must not change is compared exactly: coverage curve, poses, actions,
plan statuses, refused moves, novel-view coverage. Timings are not compared. Exits 1 on any
difference, so it can gate a change.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

SAME = ("scene_hash", "coverage", "auc", "final_coverage", "poses", "actions", "plan_statuses", "refused_moves",
        "novel_view_coverage", "n_gt_points")
"""Fields that depend only on what the planner and the simulator decided."""


def load(path: Path) -> dict[str, dict]:
    runs = {}
    for line in path.read_text().splitlines():
        if line.strip():
            run = json.loads(line)
            if run.get("error") is None:
                runs[run["key"]] = run
    return runs


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("before", type=Path, help="results.jsonl of the earlier run")
    parser.add_argument("after", type=Path, help="results.jsonl of the later run")
    args = parser.parse_args(argv)
    before, after = load(args.before), load(args.after)
    differ = 0
    print("| run | steps | final coverage | same |\n|---|---|---|---|")
    for key in sorted(before.keys() | after.keys(), key=lambda k: (before.get(k) or after[k])["scene"]):
        if key not in before or key not in after:
            run = before.get(key) or after[key]
            print(f"| {run['scene']}/{run['strategy']}/start{run['start']} | - | - | only in "
                  f"{'before' if key in before else 'after'} |")
            differ += 1
            continue
        a, b = before[key], after[key]
        changed = [field for field in SAME if a.get(field) != b.get(field)]
        differ += bool(changed)
        print(f"| {a['scene']}/{a['strategy']}/start{a['start']} | {a['steps']} | {a['final_coverage']:.4f} | "
              f"{'yes' if not changed else 'NO: ' + ', '.join(changed)} |")
    print(f"\n{len(before.keys() & after.keys())} runs in both, {differ} differ")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
