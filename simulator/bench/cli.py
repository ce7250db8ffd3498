"""``magician-bench``: the paper's evaluation protocol as one resumable command (DESIGN §8,
supplementary B.1-B.3, Tables 6-9, Fig. 9-11).

Scenes x strategies x start poses, plus one-at-a-time parameter sweeps (look-ahead N_d for
Table 8, proxy density for Table 9, ...), each run a closed-loop episode over real Zenoh against
a planner daemon: the one given by ``--connect``, or one this command starts on a free loopback
port and stops at the end, also on Ctrl-C. How runs are executed, stored, resumed and reported:
:mod:`.runner`.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Optional, Sequence

from magician.schemas import OCCUPANCY_MODELS

from .config import (
    INDOOR_SCENES,
    OUTDOOR_SCENES,
    STRATEGIES,
    SUITES,
    SWEEPS,
    BenchConfigError,
    BenchError,
    Suite,
    parse_sweep,
    plan_runs,
)
from .connection import PlannerConnection, PoolConnection
from .report import INDEX_FILE, TABLES_FILE
from .runner import BenchScenes, Terminated, duration_text, rebuild_report, run_bench


def build_parser() -> argparse.ArgumentParser:
    epilog = "suites:\n" + "\n".join(f"  {s.name}: {s.description}" for s in SUITES.values())
    epilog += "\n\nsweep parameters (applied to the strategies in brackets only):\n" + "\n".join(
        f"  {p.name} [{', '.join(p.strategies)}]: {p.help}" for p in SWEEPS.values())
    parser = argparse.ArgumentParser(
        prog="magician-bench", formatter_class=argparse.RawDescriptionHelpFormatter, epilog=epilog,
        description="Benchmark the planner strategies with the paper's protocol: scenes x strategies x start poses "
        "(x parameter sweeps), closed-loop over Zenoh. Resumable: finished runs in DIR/results.jsonl are skipped. "
        "Writes tables (supplementary Tables 6-9 layout), coverage curves, the Fig. 9 std chart, trajectory figures "
        "and DIR/index.md.")
    parser.add_argument("--suite", choices=sorted(SUITES), default="default", help="run set (default: %(default)s)")
    parser.add_argument("--scenes", nargs="+", default=None, metavar="SCENE",
                        help="scenes instead of the suite's: built-in names (outdoor: "
                        f"{', '.join(OUTDOOR_SCENES)}; indoor: {', '.join(INDOOR_SCENES)}) or mesh files")
    parser.add_argument("--strategies", nargs="+", default=None, choices=STRATEGIES, help="strategies instead of the suite's")
    parser.add_argument("--starts", type=int, default=None, help="use start poses 0..N-1 (default: the suite's)")
    parser.add_argument("--steps", type=int, default=None, help="moves per episode (default: the suite's)")
    parser.add_argument("--occupancy", default=None, choices=OCCUPANCY_MODELS,
                        help="the planner's occupancy model for every run (default: the planner's, geometric); "
                        "compare models side by side with --sweep occupancy=geometric,learned")
    parser.add_argument("--weights", default=None, metavar="NAME",
                        help="with --occupancy learned: the weights every run uses, by name (default: the shipped "
                        "ones); compare weights with --sweep occupancy_weights=A,B")
    parser.add_argument("--occupancy-weights", action="append", default=[], metavar="DIR",
                        help="a folder of extra weights (*.pt) for the daemon magician-bench starts, as "
                        "magician-service --occupancy-weights (repeatable)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the scenes, sessions and novel views (default: %(default)s)")
    parser.add_argument("--sweep", action="append", default=[], metavar="NAME=V1,V2,...",
                        help="also run NAME at each value, others at the suite's settings (repeatable; see below)")
    target = parser.add_mutually_exclusive_group()
    target.add_argument("--connect", default=None, metavar="ENDPOINT", action="append",
                        help="use a running daemon at this Zenoh endpoint instead of starting one (repeatable with "
                        "--pool: every planner reachable there)")
    target.add_argument("--device", default="auto", choices=("cpu", "cuda", "auto"),
                        help="device of the daemon magician-bench starts (default: %(default)s)")
    parser.add_argument("--planner", default=None, help="planner name of the daemon (default: 'default' with --connect); "
                        "with --pool, a comma-separated list of names (default: every planner that announces itself)")
    parser.add_argument("--pool", action="store_true",
                        help="run over every alive planner at the --connect endpoint(s) (magician.client.PlannerPool): "
                        "each episode's session goes to the least-loaded one")
    parser.add_argument("--parallel", type=int, default=None, metavar="N",
                        help="episodes at once (default: 1; with --pool, one per alive planner); each is a simulator "
                        "process thread of its own, so leave this machine a core per episode")
    parser.add_argument("--daemon-threads", type=int, default=None, metavar="N",
                        help="torch threads of the daemon magician-bench starts (OMP_NUM_THREADS; default: the "
                        "environment's, else the daemon's own default of 1, which was 1.1x faster end to end than 2 "
                        "on an idle 2-core machine and 30x faster on a busy one)")
    parser.add_argument("--out", default=None, metavar="DIR", help="output folder (default: runs/bench/<suite>)")
    parser.add_argument("--no-novel-views", action="store_true", help="skip the novel-view evaluation")
    parser.add_argument("--report-only", action="store_true", help="rebuild the report from DIR/results.jsonl, run nothing")
    parser.add_argument("--plan-timeout", type=float, default=300.0, help="seconds one plan may take (default: %(default)s)")
    parser.add_argument("--cache-dir", default=None, help="ground-truth cache folder (default: ~/.cache/magician)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    from ..viz import viz_argument  # the live viewer (README "Live viewer"); rerun is optional

    parser.add_argument("--viz", type=viz_argument, default=None, metavar="SPEC",
                        help="show the first run in rerun: save:FILE.rrd or serve[:PORT] (web viewer on loopback; "
                        "needs pip install 'magician[viz]')")
    return parser


def suite_from_args(args) -> Suite:
    """The suite with the command line's overrides, validated."""
    suite = SUITES[args.suite]
    changes = {}
    if args.scenes:
        changes["scenes"] = tuple(dict.fromkeys(args.scenes))
    if args.strategies:
        changes["strategies"] = tuple(dict.fromkeys(args.strategies))
    if args.starts is not None:
        if not 1 <= args.starts <= 5:
            raise BenchConfigError(f"--starts must be 1..5 (the scenes have five start poses), got {args.starts}")
        changes["starts"] = args.starts
    if args.steps is not None:
        if args.steps < 1:
            raise BenchConfigError(f"--steps must be at least 1, got {args.steps}")
        changes["steps"] = args.steps
    if args.occupancy is not None or args.weights is not None:
        changes["planner"] = suite.planner.replace(
            **({"occupancy": args.occupancy} if args.occupancy is not None else {}),
            **({"occupancy_weights": args.weights} if args.weights is not None else {}))
    return dataclasses.replace(suite, **changes)


def _raise_terminated(signum, frame) -> None:
    raise Terminated()


def main(argv: Optional[Sequence[str]] = None) -> int:
    import signal
    import threading

    parser = build_parser()
    args = parser.parse_args(argv)
    if threading.current_thread() is not threading.main_thread():
        return _main(args)
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        return _main(args)
    finally:
        signal.signal(signal.SIGTERM, previous)


def _main(args) -> int:
    out_dir = Path(args.out or f"runs/bench/{args.suite}")
    try:
        if args.report_only:
            index = rebuild_report(out_dir)
            print(f"[bench] wrote {index} and {out_dir / TABLES_FILE}")
            return 0
        suite = suite_from_args(args)
        sweeps = dict(parse_sweep(text) for text in args.sweep)
        for name in sweeps:
            if not set(SWEEPS[name].strategies) & set(suite.strategies):
                raise BenchConfigError(f"--sweep {name} applies to {', '.join(SWEEPS[name].strategies)}, "
                                       "none of which is among the strategies")
        runs = plan_runs(suite, args.seed, sweeps)
        scenes = BenchScenes(args.seed, out_dir, args.cache_dir, suite.novel_views, suite.novel_candidates,
                             novel_views=not args.no_novel_views, progress=not args.no_progress)
        for name in suite.scenes:
            if scenes.scene(name).spec.n_starts < suite.starts:
                raise BenchConfigError(f"scene {name} has only {scenes.scene(name).spec.n_starts} start poses")
        out_dir.mkdir(parents=True, exist_ok=True)
        print(f"[bench] {suite.description}" if not (args.scenes or args.strategies or args.starts or args.steps)
              else f"[bench] suite {suite.name} with {', '.join(suite.scenes)}; {', '.join(suite.strategies)}; "
              f"{suite.starts} starts; {suite.steps} steps")
        if not args.plan_timeout > 0:
            raise BenchConfigError(f"--plan-timeout must be positive, got {args.plan_timeout}")
        if args.daemon_threads is not None and (args.connect or args.daemon_threads < 1):
            raise BenchConfigError("--daemon-threads wants N >= 1 and applies only to the daemon magician-bench starts")
        if args.parallel is not None and args.parallel < 1:
            raise BenchConfigError(f"--parallel must be at least 1, got {args.parallel}")
        if args.pool:
            if not args.connect:
                raise BenchConfigError("--pool needs --connect ENDPOINT (repeatable): where the planners are")
            connection = PoolConnection(args.connect, args.planner.split(",") if args.planner else None)
            parallel = args.parallel or len(connection.alive())
            print(f"[bench] pool: {', '.join(connection.alive())}; {parallel} episode(s) at once")
        else:
            if args.connect and len(args.connect) > 1:
                raise BenchConfigError("several --connect endpoints need --pool")
            if args.planner is not None:
                from magician.schemas.keys import check_name

                try:
                    check_name(args.planner)
                except ValueError as exc:
                    raise BenchConfigError(str(exc)) from None
            if args.connect and args.occupancy_weights:
                raise BenchConfigError("--occupancy-weights is for the daemon magician-bench starts; start the one at "
                                       "--connect with magician-service --occupancy-weights instead")
            connection = PlannerConnection(args.connect[0] if args.connect else None, args.planner, args.device,
                                           out_dir, threads=args.daemon_threads,
                                           daemon_args=[a for d in args.occupancy_weights
                                                        for a in ("--occupancy-weights", str(Path(d).resolve()))])
            parallel = args.parallel or 1
        with connection:
            outcome = run_bench(suite, runs, out_dir, connection, scenes, plan_timeout=args.plan_timeout,
                                progress=not args.no_progress, parallel=parallel, viz=args.viz)
        if outcome.interrupted:
            return 143 if outcome.interrupted == "SIGTERM" else 130
        print(f"[bench] {outcome.finished} runs finished, {outcome.failed} failed, {outcome.skipped} skipped "
              f"in {duration_text(outcome.wall_s)}; report: {out_dir / INDEX_FILE}")
        return 1 if outcome.failed else 0
    except BenchConfigError as exc:
        print(f"magician-bench: {exc}", file=sys.stderr)
        return 2
    except BenchError as exc:
        print(f"magician-bench: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as exc:  # before the first run (loading scenes, starting the daemon)
        print("magician-bench: interrupted", file=sys.stderr)
        return 143 if isinstance(exc, Terminated) else 130


if __name__ == "__main__":
    sys.exit(main())
