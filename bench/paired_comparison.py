"""Paired comparison of two planner configurations over the same scenes, starts and seeds: the
mean difference of a metric with a bootstrap 95 % interval and a sign test, per tier (outdoor,
indoor, all). A script that reads ``magician-bench`` results and prints; it runs nothing.

    python bench/paired_comparison.py runs/bench/default/results.jsonl
    python bench/paired_comparison.py R.jsonl --a strategy=magician,occupancy=learned --b strategy=greedy,occupancy=learned
    python bench/paired_comparison.py R.jsonl --a occupancy=learned --b occupancy=geometric --metric final_coverage

A side is a comma-separated list of ``key=value`` filters on a row: ``strategy``, ``scene``, ``kind``
or any planner setting (``occupancy``, ``discount``, ``horizon`` ...; a setting a row does not spell
out has its default). Runs pair up when scene, start and seed agree.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from scipy.stats import binomtest

DEFAULTS = {"occupancy": "geometric", "discount": 0.7, "gain_stall_plans": 0}


def row_value(row: dict, key: str):
    if key in ("strategy", "scene", "kind", "robot", "start", "seed", "source"):
        return row.get(key)
    settings = row.get("settings") or {}
    return settings.get(key, DEFAULTS.get(key))


def matches(row: dict, filters: dict[str, str]) -> bool:
    for key, want in filters.items():
        got = row_value(row, key)
        if isinstance(got, (int, float)) and not isinstance(got, bool):
            if not np.isclose(float(got), float(want)):
                return False
        elif str(got) != want:
            return False
    return True


def parse_side(text: str) -> dict[str, str]:
    pairs = [part.split("=", 1) for part in text.split(",") if part]
    if any(len(p) != 2 for p in pairs):
        raise SystemExit(f"paired_comparison: a side is key=value[,key=value...], got {text!r}")
    return {k.strip(): v.strip() for k, v in pairs}


def paired(rows: list[dict], a: dict, b: dict, metric: str) -> list[tuple[str, int, float, float]]:
    """(scene, start, A's value, B's value) for every run both sides have."""
    def index(filters):
        found: dict[tuple, dict] = {}
        for r in rows:
            if r.get("error") or not matches(r, filters):
                continue
            key = (r["scene"], r["start"], r["seed"])
            if key in found:
                raise SystemExit(f"paired_comparison: {filters} matches more than one run of {key[0]} start {key[1]} "
                                 "(other settings differ): add a filter, e.g. occupancy=geometric")
            found[key] = r
        return found

    side_a, side_b = index(a), index(b)
    return [(k[0], k[1], float(side_a[k][metric]), float(side_b[k][metric])) for k in sorted(side_a.keys() & side_b.keys())]


def summary(differences: np.ndarray, seed: int = 0, resamples: int = 10_000) -> dict:
    rng = np.random.default_rng(seed)
    n = len(differences)
    means = differences[rng.integers(0, n, size=(resamples, n))].mean(axis=1)
    wins, losses = int((differences > 0).sum()), int((differences < 0).sum())
    p = binomtest(wins, wins + losses).pvalue if wins + losses else 1.0
    return {"n": n, "mean": float(differences.mean()), "ci_low": float(np.percentile(means, 2.5)),
            "ci_high": float(np.percentile(means, 97.5)), "wins": wins, "losses": losses, "ties": n - wins - losses,
            "sign_test_p": float(p)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", nargs="+", type=Path, help="results.jsonl files of magician-bench")
    parser.add_argument("--a", default="strategy=magician",
                        help="side A: key=value[,key=value...] over strategy, scene, kind, robot, start, seed, source "
                        "(the results folder's name) or a planner setting (default: %(default)s)")
    parser.add_argument("--b", default="strategy=greedy", help="side B (default: %(default)s)")
    parser.add_argument("--metric", default="auc", help="row field compared (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the bootstrap (default: %(default)s)")
    parser.add_argument("--json", type=Path, help="also write the summary here")
    parser.add_argument("--per-run", action="store_true", help="print every pair")
    args = parser.parse_args(argv)
    # "source" is the folder a row's results.jsonl lies in: two runs of the same code-level settings
    # (before and after a change) compare as source=DIR_A against source=DIR_B.
    rows = [{**json.loads(line), "source": path.parent.name}
            for path in args.results for line in path.read_text().splitlines() if line.strip()]
    a, b = parse_side(args.a), parse_side(args.b)
    pairs = paired(rows, a, b, args.metric)
    if not pairs:
        print(f"paired_comparison: no run of {args.a} pairs with one of {args.b}", file=sys.stderr)
        return 1
    kind_of = {r["scene"]: r.get("kind", "?") for r in rows}
    out = {}
    print(f"{args.metric}: A = {args.a}  vs  B = {args.b}  (A - B, bootstrap 95 % interval, sign test)")
    print("| tier | pairs | mean A | mean B | A - B | 95 % interval | wins / losses / ties | sign p |")
    print("|---|---:|---:|---:|---:|---|---|---:|")
    for tier in ("outdoor", "indoor", "all"):
        sel = [p for p in pairs if tier == "all" or kind_of.get(p[0]) == tier]
        if not sel:
            continue
        va, vb = np.array([p[2] for p in sel]), np.array([p[3] for p in sel])
        s = summary(va - vb, args.seed)
        out[tier] = {**s, "mean_a": float(va.mean()), "mean_b": float(vb.mean())}
        print(f"| {tier} | {s['n']} | {va.mean():.3f} | {vb.mean():.3f} | {s['mean']:+.3f} | "
              f"[{s['ci_low']:+.3f}, {s['ci_high']:+.3f}] | {s['wins']} / {s['losses']} / {s['ties']} | {s['sign_test_p']:.3f} |")
    if args.per_run:
        for scene, start, x, y in pairs:
            print(f"  {scene} start {start}: {x:.3f} - {y:.3f} = {x - y:+.3f}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
