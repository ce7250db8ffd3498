"""The daemon under hostile load (issue 13): measures and prints, on a fresh ``magician-service``.

1. ``health`` latency while an 8 s plan runs, next to the idle latency;
2. another session's ``observe`` latency while one session keeps the worker busy with 8 s plans
   (round robin: it waits for at most the plan in progress);
3. a flood of oversized payloads from several threads: every one refused with
   ``resource_exhausted``, the peak resident size against the budget;
4. sessions of ``proxy_density`` 64 created until the memory budget refuses one.

    python bench/hostile_load.py [--max-memory 3G] [--flood 25x200M] [--plan-s 8]
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from magician.client import PlannerClient, ResourceExhausted
from magician.schemas import ENCODING, Box, DroneGridSpace, Intrinsics, PlanParams, SessionSpec, procedure_key, unpack
from magician.service.budget import parse_size
from magician.simulator import daemon as service_process

LONG = dict(horizon=200, beam_width=256)


def spec(**overrides) -> SessionSpec:
    box = Box(min=(-10.0, -10.0, 0.0), max=(10.0, 10.0, 20.0))
    fields = dict(bounds=box, action_space=DroneGridSpace(camera_box=box, nx=5, ny=5, nz=3),
                  sensor_intrinsics=Intrinsics.from_vertical_fov(64, 48), strategy="magician",
                  params=PlanParams(horizon=10))
    return SessionSpec(**{**fields, **overrides})


def frame(s: SessionSpec, distance: float = 5.0):
    pose = s.action_space.pose((2, 2, 1, 2, 0))
    return np.full((s.sensor_intrinsics.height, s.sensor_intrinsics.width), distance, np.float32), pose


def quantiles(ms: list[float]) -> str:
    q = np.percentile(ms, [50, 95, 100])
    return f"p50 {q[0]:7.2f} ms  p95 {q[1]:7.2f} ms  max {q[2]:7.2f} ms  (n={len(ms)})"


def timed(fn, *args, **kwargs) -> float:
    t0 = time.perf_counter()
    fn(*args, **kwargs)
    return (time.perf_counter() - t0) * 1e3


def health_during_plan(client: PlannerClient, plan_s: float) -> None:
    idle = [timed(client.health) for _ in range(50)]
    s = spec()
    with client.create_session(s) as session:
        session.observe(*frame(s))
        plan = threading.Thread(target=session.plan, kwargs=dict(timeout=plan_s + 60, deadline_s=plan_s, **LONG))
        plan.start()
        while client.metrics().running == 0:
            time.sleep(0.005)
        busy = []
        while plan.is_alive():
            busy.append(timed(client.health))
            time.sleep(0.05)
        plan.join()
    print(f"1. health, idle:                  {quantiles(idle)}")
    print(f"   health, during a {plan_s:g} s plan:   {quantiles(busy)}")


def observe_behind_plans(client: PlannerClient, plan_s: float, n_plans: int = 3) -> None:
    s = spec()
    with client.create_session(s) as a, client.create_session(s) as b:
        a.observe(*frame(s))
        b.observe(*frame(s))
        stop = threading.Event()

        def plans():
            for _ in range(n_plans):
                a.plan(timeout=plan_s + 60, deadline_s=plan_s, **LONG)
            stop.set()

        worker = threading.Thread(target=plans)
        worker.start()
        waits, seq = [], 100
        while not stop.is_set():
            waits.append(timed(b.observe, *frame(s, 5.0 + (seq % 7)), seq=seq))
            seq += 1
        worker.join()
    print(f"2. observe of B while A runs {n_plans} x {plan_s:g} s plans: {quantiles(waits)}  "
          f"(bound: one plan's budget, {plan_s * 1e3:.0f} ms)")


def flood(client: PlannerClient, planner: str, n: int, size: int, threads: int = 5) -> None:
    blob = b"\0" * size
    codes: list[str] = []
    lock = threading.Lock()
    peak = [0]
    done = threading.Event()

    def send(k: int):
        for _ in range(k):
            for reply in client.zenoh_session.get(procedure_key(planner, "health"), payload=blob, encoding=ENCODING,
                                                  timeout=60.0):
                code = "ok" if reply.ok is not None else unpack(reply.err.payload.to_bytes()).get("code", "?")
                with lock:
                    codes.append(code)

    def watch():
        while not done.is_set():
            peak[0] = max(peak[0], client.metrics().rss_bytes)
            time.sleep(0.02)

    watcher = threading.Thread(target=watch)
    watcher.start()
    t0 = time.perf_counter()
    senders = [threading.Thread(target=send, args=(n // threads + (i < n % threads),)) for i in range(threads)]
    for t in senders:
        t.start()
    for t in senders:
        t.join()
    elapsed = time.perf_counter() - t0
    done.set()
    watcher.join()
    metrics = client.metrics()
    counts = {c: codes.count(c) for c in sorted(set(codes))}
    print(f"3. flood of {n} x {size / 2**20:.0f} MiB health queries from {threads} threads in {elapsed:.1f} s: "
          f"replies {counts}; peak RSS {peak[0] / 2**20:.0f} MiB of a {metrics.memory_budget_bytes / 2**20:.0f} MiB "
          f"budget; health after: {client.health().status}")


def sessions_until_refused(client: PlannerClient, density: float = 64.0, most: int = 16) -> None:
    heavy = spec(planner={"proxy_density": density})
    opened = []
    try:
        for _ in range(most):
            opened.append(client.create_session(heavy, timeout=120.0))
        print(f"4. {most} sessions of proxy_density {density:g} all fit (raise the density or lower --max-memory)")
    except ResourceExhausted as exc:
        m = client.metrics()
        print(f"4. sessions of proxy_density {density:g}: {len(opened)} opened, the next refused: {exc.message}")
        print(f"   reserved {m.memory_reserved_bytes / 2**20:.0f} MiB, RSS {m.rss_bytes / 2**20:.0f} MiB, "
              f"budget {m.memory_budget_bytes / 2**20:.0f} MiB")
    finally:
        for s in opened:
            s.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--max-memory", default="3G", help="the daemon's --max-memory (default: %(default)s)")
    parser.add_argument("--flood", default="25x200M", help="N x SIZE of the payload flood (default: %(default)s)")
    parser.add_argument("--plan-s", type=float, default=8.0, help="length of the long plans, s (default: %(default)s)")
    args = parser.parse_args()
    n, size = args.flood.split("x")
    endpoint = service_process.loopback_endpoint()
    log = Path(tempfile.mkdtemp(prefix="hostile-")) / "service.log"
    process = service_process.start_daemon(endpoint, "hostile", "cpu", log, extra_args=["--max-memory", args.max_memory])
    try:
        with PlannerClient(endpoint, planner="hostile", timeout=30.0, retry_s=0) as client:
            service_process.wait_until_ready(client, 60.0, process)
            print(f"daemon: --max-memory {args.max_memory}, log {log}")
            health_during_plan(client, args.plan_s)
            observe_behind_plans(client, args.plan_s)
            flood(client, "hostile", int(n), parse_size(size))
            sessions_until_refused(client)
            print(f"daemon alive at the end: {process.poll() is None}")
    finally:
        service_process.stop_daemon(process)


if __name__ == "__main__":
    main()
