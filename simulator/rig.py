"""The simulated robot of a scene in one bundle: the Embree ray caster of the true mesh, the depth
sensor and the robot's safety layer, built the same way wherever an episode is played.

The robot follows the scene's spec (:meth:`~.scenes.spec.SceneSpec.make_robot`): a drone
(:class:`~.robot.Robot`) or, for a planar spec, the wheeled :class:`~.robot.PlanarRobot`. The sensor
and the robot share the caster, so the scene's BVH is built once.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import trimesh

from magician.schemas import DEFAULT_SENSOR_INTRINSICS, Intrinsics

from .robot import Robot
from .sensor import DepthSensor, RayCaster

if TYPE_CHECKING:
    from .scenes import Scene, SceneSpec


@dataclass
class Rig:
    """What plays the robot in a scene. ``robot`` counts its refused moves: one rig per episode."""

    caster: RayCaster
    sensor: DepthSensor
    robot: Robot

    @classmethod
    def of(cls, mesh: trimesh.Trimesh, spec: "SceneSpec", intrinsics: Intrinsics = DEFAULT_SENSOR_INTRINSICS) -> "Rig":
        """The rig on ``mesh`` for ``spec``: its sensor range, its robot; ``intrinsics`` of the sensor."""
        caster = RayCaster(mesh)
        sensor = DepthSensor(mesh, intrinsics, max_range=spec.sensor_range, caster=caster)
        return cls(caster=caster, sensor=sensor, robot=spec.make_robot(mesh, caster=caster))


def simulator_for(scene: "Scene", intrinsics: Intrinsics = DEFAULT_SENSOR_INTRINSICS) -> Rig:
    """The rig of a loaded scene (:meth:`Rig.of` on its mesh and spec)."""
    return Rig.of(scene.mesh, scene.spec, intrinsics)
