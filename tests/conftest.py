"""Shared fixtures: a real planner daemon on a free loopback port, a client, small session specs.

The daemon is one subprocess (``python -m magician.service``) for the whole test session; tests that
need to stop or freeze a daemon start their own with the ``spawn_daemon`` fixture.
"""

from __future__ import annotations

import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

from magician.client import PlannerClient, PlannerUnavailable
from magician.schemas import Box, DroneGridSpace, Intrinsics, PlanarSpace, PlanParams, SessionSpec
from magician.simulator import daemon as service_process

SMALL_INTRINSICS = Intrinsics.from_vertical_fov(64, 48)
STOP_TIMEOUT_S = service_process.STOP_TIMEOUT_S


@pytest.fixture(scope="session", autouse=True)
def compiled_renderer() -> None:
    """Compile (or load) the numba renderer once, before any daemon starts: a fresh clone has no
    kernel cache yet, and daemons compiling at the same time would each take ~15 s to get ready."""
    import torch

    from magician.service.render import warm_up_renderer

    warm_up_renderer(torch.device("cpu"))


@dataclass
class Daemon:
    endpoint: str
    planner: str
    process: subprocess.Popen
    log_dir: Path
    extra: dict = field(default_factory=dict)

    @property
    def stderr(self) -> str:
        return (self.log_dir / "stderr.txt").read_text()

    @property
    def stdout(self) -> str:
        return (self.log_dir / "stdout.txt").read_text()

    def stop(self) -> int:
        """SIGTERM, wait up to STOP_TIMEOUT_S, then SIGKILL; return the exit code seen."""
        return service_process.stop_daemon(self.process, STOP_TIMEOUT_S, killed_code=-9999)  # -9999: did not stop in time


def start_daemon(log_dir: Path, planner: str = "test", *args: str) -> Daemon:
    """Start ``magician-service`` on a free port and wait until its liveliness token is seen."""
    endpoint = service_process.loopback_endpoint()
    log_dir.mkdir(parents=True, exist_ok=True)
    process = service_process.start_daemon(endpoint, planner, "cpu", log_dir / "stdout.txt",
                                           stderr_path=log_dir / "stderr.txt", extra_args=args)
    daemon = Daemon(endpoint=endpoint, planner=planner, process=process, log_dir=log_dir)
    with PlannerClient(endpoint, planner=planner, timeout=5.0) as probe:
        try:
            service_process.wait_until_ready(probe, 60.0, process)
        except PlannerUnavailable:
            process.kill()
            process.wait()
            raise RuntimeError(f"daemon did not become ready; stderr:\n{daemon.stderr}") from None
    return daemon


@pytest.fixture(scope="session")
def daemon(tmp_path_factory):
    d = start_daemon(tmp_path_factory.mktemp("daemon"))
    yield d
    rc = d.stop()
    assert rc == 0, f"daemon exited with {rc} after SIGTERM; stderr:\n{d.stderr}"


@pytest.fixture
def spawn_daemon(tmp_path):
    """Factory of extra daemons for tests that stop or freeze one; each is stopped at teardown."""
    started: list[Daemon] = []

    def spawn(planner: str = "test", *args: str) -> Daemon:
        started.append(start_daemon(tmp_path / f"daemon{len(started)}", planner, *args))
        return started[-1]

    yield spawn
    for d in started:
        d.stop()


@pytest.fixture
def unused_endpoint() -> str:
    """A loopback endpoint nothing listens on."""
    return service_process.loopback_endpoint()


@pytest.fixture(scope="session")
def client(daemon):
    with PlannerClient(daemon.endpoint, planner=daemon.planner, timeout=10.0) as c:
        c.wait_until_ready(timeout=10.0)
        yield c


@pytest.fixture(scope="session")
def small_spec() -> Callable[..., SessionSpec]:
    """Factory of small, fast specs: a 20 m box, a 5x5x3 drone grid (or a planar robot), 64x48 frames."""

    def make(kind: str = "drone_grid", **overrides) -> SessionSpec:
        box = Box(min=(-10.0, -10.0, 0.0), max=(10.0, 10.0, 20.0))
        if kind == "drone_grid":
            space = DroneGridSpace(camera_box=box, nx=5, ny=5, nz=3)
        else:
            space = PlanarSpace(area=box, camera_height=1.5, step=2.0, turn_deg=45.0)
        fields = dict(bounds=box, action_space=space, sensor_intrinsics=SMALL_INTRINSICS, params=PlanParams(horizon=6),
                      strategy="random")
        fields.update(overrides)
        return SessionSpec(**fields)

    return make


@pytest.fixture(scope="session")
def frame() -> Callable[..., tuple[np.ndarray, np.ndarray]]:
    """Factory of posed frames: a fronto-parallel wall ``distance`` metres ahead of a grid pose."""

    def make(spec: SessionSpec, distance: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
        space = spec.action_space
        if isinstance(space, DroneGridSpace):
            pose = space.pose((2, 2, 1, 2, 0))  # centre of the grid, level, looking along +X
        else:
            pose = space.pose((0.0, 0.0, 0.0))
        depth = np.full((spec.sensor_intrinsics.height, spec.sensor_intrinsics.width), distance, np.float32)
        return depth, pose

    return make
