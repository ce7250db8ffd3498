"""What the session journal costs: one observe record (a 456x256 float32 frame) under each fsync
policy, and a snapshot (then its recovery) of a default-density session after a few frames.
A script that measures and prints medians, not a test.

    python bench/journal_cost.py                     # journal in a temporary folder under /tmp
    python bench/journal_cost.py --dir /var/lib/x    # on the disk the daemon's state_dir will use

fsync costs depend entirely on the file system and the disk under ``--dir`` (printed first): on a
tmpfs they are free, on a network disk they can be milliseconds.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")  # as the daemon

import numpy as np  # noqa: E402
import torch  # noqa: E402
import trimesh  # noqa: E402

from magician.schemas import Box, DroneGridSpace, ObserveRequest, SessionSpec, pack, unpack  # noqa: E402
from magician.service.journal import JournalStore, restore  # noqa: E402
from magician.service.occupancy import create_occupancy  # noqa: E402
from magician.service.session_state import SessionState  # noqa: E402
from magician.service.strategies import STRATEGIES  # noqa: E402
from magician.simulator.sensor import DepthSensor  # noqa: E402


def file_system(path: Path) -> str:
    """'<type> on <device>' of the mount holding ``path`` (from /proc/mounts)."""
    best = ("?", "?", "")
    for line in Path("/proc/mounts").read_text().splitlines():
        device, mount, kind = line.split()[:3]
        if str(path.resolve()).startswith(mount) and len(mount) >= len(best[2]):
            best = (kind, device, mount)
    return f"{best[0]} on {best[1]}"


def median_ms(times: list[float]) -> str:
    return f"{1e3 * statistics.median(times):.3f} ms (p90 {1e3 * sorted(times)[int(0.9 * len(times))]:.3f})"


def make_spec() -> SessionSpec:
    box = Box(min=(-25.0, -25.0, 0.0), max=(25.0, 25.0, 25.0))
    space = DroneGridSpace(camera_box=Box(min=(-20.0, -20.0, 2.0), max=(20.0, 20.0, 20.0)), nx=9, ny=9, nz=4)
    return SessionSpec(bounds=box, action_space=space, strategy="magician")  # default sensor and density


def scene() -> trimesh.Trimesh:
    parts = [trimesh.creation.box(extents=(60, 60, 1.0)).apply_translation((0, 0, -0.5))]
    for x, y, h in ((-8, 0, 12.0), (8, 5, 7.0), (0, -10, 4.0)):
        parts.append(trimesh.creation.box(extents=(6, 6, h)).apply_translation((x, y, h / 2)))
    return trimesh.util.concatenate(parts)


def observe_cost(state_dir: Path, payload: bytes, policy: str, n: int) -> list[float]:
    store = JournalStore(state_dir / policy, fsync=policy, snapshot_every=10**9)
    journal = store.create("bench", {"session_id": "bench", "token": "x"})
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        journal.observe(payload)
        times.append(time.perf_counter() - t0)
    journal.close()
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dir", type=Path, default=None, help="folder to journal in (default: a temporary one)")
    parser.add_argument("--records", type=int, default=60, help="observe records per policy")
    parser.add_argument("--frames", type=int, default=8, help="frames integrated before the snapshot")
    args = parser.parse_args()
    torch.set_num_threads(1)
    root = Path(tempfile.mkdtemp(prefix="journal-cost-", dir=args.dir))
    print(f"journal folder {root} ({file_system(root)}), torch {torch.__version__}, 1 thread")

    spec = make_spec()
    intrinsics = spec.sensor_intrinsics
    sensor = DepthSensor(scene(), intrinsics, max_range=spec.sensor_range)
    pose = spec.action_space.pose((2, 4, 1, 2, 0))
    payload = pack(ObserveRequest(seq=0, depth=sensor.render(pose), pose=pose))
    print(f"observe payload: {intrinsics.width}x{intrinsics.height} float32 frame, {len(payload) / 1024:.0f} KiB")
    for policy in ("always", "interval", "never"):
        print(f"  observe() record, fsync={policy:8s}: {median_ms(observe_cost(root, payload, policy, args.records))}")

    session = SessionState("bench", spec, torch.device("cpu"), STRATEGIES["magician"], create_occupancy(spec.planner))
    header = {"session_id": "bench", "token": "x", "spec": spec.model_dump(mode="json"), "created_at": time.time()}
    store = JournalStore(root / "snapshot")
    journal = store.create("bench", header)
    node = (2, 4, 1, 2, 0)
    for seq in range(args.frames):
        pose = spec.action_space.pose(node)
        body = pack(ObserveRequest(seq=seq, depth=sensor.render(pose), pose=pose))
        session.integrate(ObserveRequest.model_validate(unpack(body)))  # as the daemon decodes it
        journal.observe(body)
        node = spec.action_space.neighbours(node)[seq % 3][1]
    print(f"session: {len(session.proxies)} proxies, {len(session.map)} map points, {session.n_frames} frames")
    t_state, t_snap = [], []
    for _ in range(5):
        t0 = time.perf_counter()
        session.state_dict()
        t_state.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        journal.snapshot(session)
        t_snap.append(time.perf_counter() - t0)
    size = max(p.stat().st_size for p in journal.directory.glob("snapshot-*.pt"))
    print(f"  state_dict():             {median_ms(t_state)}")
    print(f"  snapshot() (fsynced):     {median_ms(t_snap)}, {size / 2**20:.2f} MiB")
    journal.detach()
    t_recover, t_restore = [], []
    for _ in range(3):
        t0 = time.perf_counter()
        (recovered,) = store.recover()
        t_recover.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        restore(recovered, lambda h: SessionState("bench", spec, torch.device("cpu"), STRATEGIES["magician"],
                                                  create_occupancy(spec.planner)))
        t_restore.append(time.perf_counter() - t0)
    print(f"  recover() (read snapshot):     {median_ms(t_recover)}")
    print(f"  restore() (new session + load): {median_ms(t_restore)}")
    shutil.rmtree(root)


if __name__ == "__main__":
    main()
