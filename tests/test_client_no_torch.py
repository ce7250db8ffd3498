"""The client SDK works on a robot without torch, scipy or trimesh: run it in a subprocess where
importing those fails, against the real daemon."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

BLOCKED = ("torch", "scipy", "trimesh")

# Installed first in the child: any import of a blocked package (or a submodule) raises.
BLOCKER = textwrap.dedent(
    f"""
    import importlib.abc, sys

    class Blocker(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.partition(".")[0] in {BLOCKED!r}:
                raise ModuleNotFoundError(f"{{name}} is blocked in this test", name=name)
            return None

    sys.meta_path.insert(0, Blocker())
    """
)

SCRIPT = textwrap.dedent(
    """
    import json, sys
    endpoint, planner = sys.argv[1], sys.argv[2]
    out = {}
    try:
        import torch
        out["torch_import"] = "succeeded"
    except ImportError as exc:
        out["torch_import"] = f"failed: {exc}"

    import numpy as np
    from magician.client import PlannerClient
    from magician.schemas import Box, DroneGridSpace, Intrinsics, SessionSpec

    box = Box(min=(-10, -10, 0), max=(10, 10, 20))
    space = DroneGridSpace(camera_box=box, nx=5, ny=5, nz=3)
    spec = SessionSpec(bounds=box, action_space=space, sensor_intrinsics=Intrinsics.from_vertical_fov(64, 48))
    with PlannerClient(endpoint, planner=planner, timeout=10.0) as client:
        client.wait_until_ready(timeout=30.0)
        out["health"] = client.health().status
        with client.create_session(spec) as session:
            reply = session.observe(np.full((48, 64), 5.0, np.float32), space.pose((2, 2, 1, 2, 0)))
            out["n_map_points"] = reply.n_map_points
            out["plan_steps"] = len(session.plan(horizon=3).actions)
    out["heavy_modules_loaded"] = sorted(m for m in sys.modules if m.partition(".")[0] in ("torch", "scipy", "trimesh"))
    print(json.dumps(out))
    """
)


def test_client_talks_to_the_daemon_without_torch_scipy_or_trimesh(daemon):
    result = subprocess.run(
        [sys.executable, "-c", BLOCKER + SCRIPT, daemon.endpoint, daemon.planner],
        capture_output=True, text=True, timeout=60,
    )
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout.strip().splitlines()[-1])
    assert out["torch_import"].startswith("failed: torch is blocked")  # the block works
    assert out["heavy_modules_loaded"] == []
    assert out["health"] == "ok"
    assert out["n_map_points"] > 0
    assert out["plan_steps"] == 3
