"""``python -m magician.client health``: ask a planner daemon whether it is up (exit code 0 if so).

Used by the service image's HEALTHCHECK; handy from a shell too.
"""

from __future__ import annotations

import argparse
import sys

from magician.schemas import DEFAULT_ENDPOINT

from .client import PlannerClient
from .errors import PlannerError


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m magician.client", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    health = sub.add_parser("health", help="print the daemon's health reply; exit 1 if it does not answer")
    health.add_argument("--connect", default=DEFAULT_ENDPOINT, help="daemon endpoint (default: %(default)s)")
    health.add_argument("--planner", default="default", help="planner name (default: %(default)s)")
    health.add_argument("--timeout", type=float, default=5.0, help="seconds to wait (default: %(default)s)")
    args = parser.parse_args(argv)
    try:
        with PlannerClient(connect=args.connect, planner=args.planner, timeout=args.timeout) as client:
            client.wait_until_ready(timeout=args.timeout)
            reply = client.health()
    except PlannerError as exc:
        print(f"unhealthy: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    print(reply.model_dump_json())
    return 0


if __name__ == "__main__":
    sys.exit(main())
