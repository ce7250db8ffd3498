"""plan() and observe() latency of an earlier commit against this tree, measured in one run.

Runs ``bench/plan_latency.py`` of each tree in turn, alternating which goes first, for a few rounds
on the same machine (noisy machines drift; interleaving shares the drift), and prints the medians
over rounds and the ratio after / before for every checkpoint. A script that measures and prints.

    python bench/latency_before_after.py --before becf9a6            # the commit before issue 10
    python bench/latency_before_after.py --before HEAD~3 --rounds 5 -- --scene statue

The earlier commit is exported with ``git archive`` into a temporary folder and imported through
``PYTHONPATH`` (its own source, this environment's packages); nothing is installed.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def export_tree(ref: str, where: Path) -> Path:
    """The source of ``ref`` under ``where/tree`` and an import root for it under ``where/pkgs``."""
    tree = where / "tree"
    tree.mkdir()
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", ref], check=True, capture_output=True).stdout
    archive_path = where / "tree.tar"
    archive_path.write_bytes(archive)
    with tarfile.open(archive_path) as tar:
        tar.extractall(tree, filter="data")
    setuptools = tomllib.loads((tree / "pyproject.toml").read_text())["tool"]["setuptools"]
    pkgs = where / "pkgs"
    for package, folder in setuptools["package-dir"].items():
        link = pkgs.joinpath(*package.split("."))
        link.parent.mkdir(parents=True, exist_ok=True)
        link.symlink_to(tree / folder, target_is_directory=True)
    return pkgs


def run_latency(tree: Path, pythonpath: Path | None, out: Path, extra: list[str]) -> dict:
    env = dict(os.environ)
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)  # ahead of the editable install of this tree
    cmd = [sys.executable, str(tree / "bench" / "plan_latency.py"), "--no-naive", "--out", str(out), *extra]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}")
    return json.loads(out.read_text())


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", required=True, help="git ref of the earlier tree (e.g. a commit hash)")
    parser.add_argument("--rounds", type=int, default=3, help="runs of each tree (default: %(default)s)")
    parser.add_argument("extra", nargs="*", help="arguments passed to plan_latency.py (after --)")
    args = parser.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="latency-before-") as tmp:
        tmp_path = Path(tmp)
        trees = {"before": (tmp_path / "tree", export_tree(args.before, tmp_path)), "after": (ROOT, None)}
        reports: dict[str, list[dict]] = {"before": [], "after": []}
        for round_ in range(args.rounds):
            order = ("before", "after") if round_ % 2 == 0 else ("after", "before")
            for which in order:
                tree, pythonpath = trees[which]
                report = run_latency(tree, pythonpath, tmp_path / f"{which}-{round_}.json", args.extra)
                reports[which].append(report)
                plans = ", ".join(f"{1000 * c['plan_p50_s']:.0f}" for c in report["checkpoints"])
                print(f"round {round_ + 1}/{args.rounds} {which:6s}: plan p50 {plans} ms, "
                      f"observe p50 {report['observe_p50_ms']:.0f} ms", flush=True)
    print_comparison(args.before, reports)
    return 0


def print_comparison(ref: str, reports: dict[str, list[dict]]) -> None:
    def median(which: str, pick) -> float:
        return statistics.median(pick(r) for r in reports[which])

    steps = [c["step"] for c in reports["after"][0]["checkpoints"]]
    print(f"\nmedians over {len(reports['after'])} rounds; before = {ref}, after = this tree\n")
    print("| measure | before ms | after ms | after / before |\n|---|---|---|---|")
    rows = [(f"plan p50 after {step} steps", lambda r, k=k: 1000 * r["checkpoints"][k]["plan_p50_s"])
            for k, step in enumerate(steps)]
    rows.append(("observe p50", lambda r: r["observe_p50_ms"]))
    for label, pick in rows:
        before, after = median("before", pick), median("after", pick)
        print(f"| {label} | {before:.0f} | {after:.0f} | {after / before:.3f} |")


if __name__ == "__main__":
    sys.exit(main())
