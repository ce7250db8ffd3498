"""``magician-service``: run the MAGICIAN planner daemon."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading

# One OpenMP thread for torch, set before torch is imported (OpenMP reads it once). The daemon's
# torch work is element-wise over ~64k proxies, where thread barriers cost more than they save:
# observe() took 141 ms with 2 threads and 66 ms with 1 on a 2-core machine (castle, in-process),
# and over Zenoh a 100-step magician episode 58 s against 51 s. The renderer's numba kernels size
# their own pool (NUMBA_NUM_THREADS, default all cores) and are unaffected. An explicit
# OMP_NUM_THREADS in the environment wins.
os.environ.setdefault("OMP_NUM_THREADS", "1")

import zenoh  # noqa: E402

from .budget import parse_size  # noqa: E402
from .device import DEVICE_CHOICES, DeviceUnavailable  # noqa: E402
from .server import ServiceConfig, run_server  # noqa: E402

_FIELDS = ServiceConfig.model_fields


def _help(name: str) -> str:
    field = _FIELDS[name]
    default = field.get_default(call_default_factory=True)
    return field.description + ("" if default in (None, []) else f" (default: {default})")


def _size(text: str) -> int:
    try:
        return parse_size(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="magician-service",
        description="MAGICIAN active-mapping planner served over Zenoh. Clients (magician.client) connect "
        "to one of the --listen endpoints and address this daemon by its --planner name.",
        epilog="Logs go to stderr. Stop with SIGINT or SIGTERM (exit code 0): a plan in flight is cancelled and "
        "replies with its best trajectory so far, queued requests get 'unavailable'. Sizes take K, M, G suffixes "
        "(powers of 1024). torch runs one OpenMP "
        "thread unless OMP_NUM_THREADS says otherwise (faster for the planner's element-wise work); "
        "the renderer's numba kernels use NUMBA_NUM_THREADS (default: all cores).",
    )
    parser.add_argument("--listen", action="append", metavar="ENDPOINT", help=_help("listen"))
    parser.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help=_help("connect"))
    parser.add_argument("--planner", default=_FIELDS["planner"].default, metavar="NAME", help=_help("planner"))
    parser.add_argument("--device", default=_FIELDS["device"].default, choices=DEVICE_CHOICES, help=_help("device"))
    parser.add_argument("--zenoh-config", metavar="FILE", help=_help("zenoh_config"))
    parser.add_argument("--max-sessions", type=int, default=_FIELDS["max_sessions"].default, metavar="N", help=_help("max_sessions"))
    parser.add_argument("--max-memory", type=_size, metavar="SIZE", help=_help("max_memory"))
    parser.add_argument("--max-request-bytes", type=_size, default=_FIELDS["max_request_bytes"].default, metavar="SIZE",
                        help=_help("max_request_bytes"))
    parser.add_argument("--max-queued-requests", type=int, default=_FIELDS["max_queued_requests"].default, metavar="N",
                        help=_help("max_queued_requests"))
    parser.add_argument("--max-queued-bytes", type=_size, metavar="SIZE", help=_help("max_queued_bytes"))
    parser.add_argument("--workers", type=int, default=_FIELDS["workers"].default, metavar="N", help=_help("workers"))
    parser.add_argument("--state-dir", metavar="DIR", help=_help("state_dir"))
    parser.add_argument("--fsync", default=_FIELDS["fsync"].default, choices=("always", "interval", "never"),
                        help=_help("fsync"))
    parser.add_argument("--occupancy-weights", action="append", default=[], metavar="DIR", help=_help("occupancy_weights"))
    parser.add_argument(
        "--log-level", default=_FIELDS["log_level"].default,
        choices=("debug", "info", "warning", "error"), help=_help("log_level"),
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        config = ServiceConfig(**vars(args))
    except ValueError as exc:  # pydantic ValidationError
        parser.error(str(exc))
    logging.basicConfig(
        stream=sys.stderr, level=config.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    zenoh.try_init_log_from_env()  # only when RUST_LOG is set; zenoh writes those logs to stdout

    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    try:
        return run_server(config, stop=stop)
    except DeviceUnavailable as exc:
        print(f"magician-service: error: {exc}", file=sys.stderr)
        return 2
    except zenoh.ZError as exc:
        print(f"magician-service: error: zenoh could not start: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
