"""Cost and effect of the wheeled robot's cylinder body (FCL) against the sphere it replaced.

On the default suite's three indoor floors: 500 random forward moves (seeded) of one step each at
the camera height, tested with both bodies, one move at a time as the safety layer tests them.
Prints milliseconds per move and how many moves each body allows that the other refuses.

    python bench/robot_body_cost.py
"""

import time

import numpy as np

from magician.simulator.robot import PlanarRobot
from magician.simulator.robot_body import GROUND_CLEARANCE, CylinderBody
from magician.simulator.scenes.library import load_scene
from magician.simulator.scenes.spec import floor_height


def main() -> None:
    for name in ("indoor_simple", "indoor_normal", "indoor_hard"):
        scene = load_scene(name)
        planar = scene.spec.planar
        rng = np.random.default_rng(0)
        lo, hi = np.asarray(planar.area.min), np.asarray(planar.area.max)
        a = rng.uniform(lo, hi, size=(500, 3))
        heading = rng.uniform(0.0, 2.0 * np.pi, 500)
        b = a + planar.step * np.c_[np.cos(heading), np.sin(heading), np.zeros(500)]
        a[:, 2] = b[:, 2] = planar.camera_height
        body = CylinderBody(scene.mesh, planar.robot_radius, floor_height(scene.mesh) + GROUND_CLEARANCE,
                            planar.camera_height + planar.robot_radius)
        ball = PlanarRobot(scene.mesh, radius=planar.robot_radius, body="sphere")
        t0 = time.perf_counter()
        cylinder_free = body.segments_free(a, b)
        t1 = time.perf_counter()
        sphere_free = np.array([ball.segment_is_free(p, q) for p, q in zip(a, b)])
        t2 = time.perf_counter()
        print(f"{name}: cylinder {1e3 * (t1 - t0) / 500:.3f} ms/move ({cylinder_free.mean():.2f} free), "
              f"sphere {1e3 * (t2 - t1) / 500:.3f} ms/move ({sphere_free.mean():.2f} free); "
              f"{int(np.sum(sphere_free & ~cylinder_free))} moves the sphere allowed hit the cylinder, "
              f"{int(np.sum(cylinder_free & ~sphere_free))} the other way")


if __name__ == "__main__":
    main()
