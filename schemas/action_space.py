"""Robot action spaces (DESIGN §5): what a session's moves are and which poses they reach.

Both sides need the same answer: the planner to enumerate moves, the simulator to place start poses
and to interpret a pose it was sent. Everything here is plain numpy.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, ClassVar, Hashable, Literal, Optional, Union

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from .codec import WIRE_CONFIG
from .geometry import MAX_COORDINATE, Box, Coordinate, angles_from_pose, pose_from_angles

GridIndex = tuple[int, int, int, int, int]
"""(ix, iy, iz, i_elevation, i_azimuth) in a :class:`DroneGridSpace`."""

PlanarState = tuple[float, float, float]
"""(x, y, yaw) of a :class:`PlanarSpace` robot; yaw is the heading about +Z from +X, radians."""

MAX_ACTION_STATES = 1_000_000
"""Most states (poses) an action space may have. Measured on one CPU core with ~200 frontier points,
frontier's breadth-first search costs 100-130 us and ~1 kB per state it visits (20,000 states: 2 s,
+63 MB; 200,000: 17 s, +376 MB; 1,000,000: 131 s, +1.0 GB): a space of 1e6 states is as much as one
plan could ever sweep, which is why the search stops after ``service.frontier.MAX_BFS_STATES``, and
a finer space only makes every search see less of it. The paper's grids have 30,000 poses
(15 x 5 x 8 positions x 50 orientations); a 1000^3 grid would have 5e10."""


class RobotSpace(BaseModel):
    """What the planner and the simulator ask of a robot's action space. A new robot is a new
    subclass (and one more member of :data:`ActionSpace`); nothing else needs to know its kind.

    A *state* is whatever the subclass moves between (a grid index, a planar (x, y, yaw)); states
    are hashable through :meth:`state_key`.
    """

    model_config = ConfigDict(**WIRE_CONFIG, frozen=True)

    @model_validator(mode="after")
    def _bounded_state_count(self) -> "RobotSpace":
        n = self.n_states
        if n is not None and n > MAX_ACTION_STATES:
            raise ValueError(f"the action space has {n:,} states ({self.state_count_explained}), more than "
                             f"the limit of {MAX_ACTION_STATES:,}: use a coarser grid or longer moves")
        return self

    def body_band(self, radius: float) -> Optional[tuple[float, float]]:
        """(bottom, top) z of a robot body that is a vertical cylinder of ``radius`` (only obstacles in
        that band block its moves, measured horizontally); ``None``: the body is a sphere of ``radius``
        round the camera centre."""
        return None

    # A space that travels on the wire (a member of ActionSpace) also defines the next three: the
    # session spec checks its size and its reach from them. The search and the frontier need none.

    @property
    def n_states(self) -> int | None:
        """How many distinct states (poses) the space has, bounded by :data:`MAX_ACTION_STATES`;
        ``None``: not counted (a space used in-process only)."""
        return None

    @property
    def state_count_explained(self) -> str:
        """How :attr:`n_states` is made up, for messages (e.g. "10 x 10 x 4 positions x 50 orientations")."""
        return f"{self.n_states} states"

    def camera_span(self) -> tuple[np.ndarray, np.ndarray]:
        """([3], [3]): the lowest and highest corner of the region the camera centre may occupy, metres."""
        raise NotImplementedError

    def pose(self, state: Any) -> np.ndarray:
        """Camera-to-world 4x4 pose of ``state``."""
        raise NotImplementedError

    def camera_centre(self, state: Any) -> np.ndarray:
        """[3] camera centre of ``state``, without building its rotation (the search asks for many)."""
        raise NotImplementedError

    def neighbours(self, state: Any) -> list[tuple[str, Any]]:
        """The moves from ``state`` as ``(label, new_state)``, in the order ties are broken by."""
        raise NotImplementedError

    @property
    def max_moves(self) -> int:
        """The most moves :meth:`neighbours` offers from any state (a beam's children, at most)."""
        return len(self.MOVES)

    def snap(self, T_wc: np.ndarray) -> Any:
        """The state nearest to a camera-to-world pose (how both sides read a pose they were sent)."""
        raise NotImplementedError

    def state_key(self, state: Any) -> Hashable:
        """A hashable key that is equal for states that are the same pose."""
        raise NotImplementedError

    def position_key(self, state: Any) -> Hashable:
        """A hashable key of the position part of ``state`` (what a collision test depends on);
        :meth:`camera_centre` accepts it in place of a state."""
        raise NotImplementedError

    @property
    def max_move_length(self) -> float:
        """The longest translation one move makes, metres."""
        raise NotImplementedError

    @property
    def can_rotate(self) -> bool:
        """Whether some move turns the camera on the spot."""
        raise NotImplementedError


class DroneGridSpace(RobotSpace):
    """Camera positions at the cell centres of a regular grid over ``camera_box``, orientations on an
    elevation x azimuth grid. A move changes one index by +-1 (azimuth wraps): at most 10 neighbours."""

    kind: Literal["drone_grid"] = "drone_grid"
    camera_box: Box
    nx: int = Field(ge=1, le=1000)
    ny: int = Field(ge=1, le=1000)
    nz: int = Field(ge=1, le=1000)
    n_elevation: int = Field(default=5, ge=1, le=90)
    n_azimuth: int = Field(default=10, ge=1, le=360)
    elevation_min_deg: float = Field(default=-60.0, gt=-90.0, lt=90.0)
    elevation_max_deg: float = Field(default=60.0, gt=-90.0, lt=90.0)

    @model_validator(mode="after")
    def _elevation_order(self) -> "DroneGridSpace":
        if self.elevation_max_deg < self.elevation_min_deg:
            raise ValueError("elevation_max_deg must be >= elevation_min_deg")
        return self

    # Moves in the order used for deterministic tie-breaking.
    MOVES: ClassVar[tuple[tuple[str, int, int], ...]] = (
        ("x+", 0, 1), ("x-", 0, -1), ("y+", 1, 1), ("y-", 1, -1), ("z+", 2, 1), ("z-", 2, -1),
        ("elev+", 3, 1), ("elev-", 3, -1), ("azim+", 4, 1), ("azim-", 4, -1),
    )

    @property
    def shape(self) -> tuple[int, int, int, int, int]:
        return (self.nx, self.ny, self.nz, self.n_elevation, self.n_azimuth)

    @property
    def n_poses(self) -> int:
        return math.prod(self.shape)

    @property
    def n_states(self) -> int:
        return self.n_poses

    @property
    def state_count_explained(self) -> str:
        return f"{self.nx} x {self.ny} x {self.nz} positions x {self.n_elevation * self.n_azimuth} orientations"

    def camera_span(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.camera_box.min), np.asarray(self.camera_box.max)

    @property
    def step(self) -> np.ndarray:
        """Grid spacing per axis, metres."""
        return self.camera_box.extent / np.array([self.nx, self.ny, self.nz])

    def elevations(self) -> np.ndarray:
        if self.n_elevation == 1:
            return np.array([math.radians((self.elevation_min_deg + self.elevation_max_deg) / 2.0)])
        return np.radians(np.linspace(self.elevation_min_deg, self.elevation_max_deg, self.n_elevation))

    def azimuths(self) -> np.ndarray:
        return 2.0 * math.pi * np.arange(self.n_azimuth) / self.n_azimuth

    def position(self, ix: int, iy: int, iz: int) -> np.ndarray:
        # Plain floats: the planner's search asks for thousands of positions a plan.
        lo, hi = self.camera_box.min, self.camera_box.max
        return np.array([lo[k] + (i + 0.5) * ((hi[k] - lo[k]) / n)
                         for k, (i, n) in enumerate(((ix, self.nx), (iy, self.ny), (iz, self.nz)))])

    def positions(self) -> np.ndarray:
        """All grid positions, shape [nx, ny, nz, 3]."""
        idx = np.stack(np.meshgrid(np.arange(self.nx), np.arange(self.ny), np.arange(self.nz), indexing="ij"), -1)
        return np.asarray(self.camera_box.min) + (idx + 0.5) * self.step

    def contains_index(self, index: GridIndex) -> bool:
        return all(0 <= i < n for i, n in zip(index, self.shape))

    def pose(self, index: GridIndex) -> np.ndarray:
        ix, iy, iz, ie, ia = index
        if not self.contains_index(index):
            raise ValueError(f"grid index {tuple(index)} is outside the grid of shape {self.shape}")
        return pose_from_angles(self.position(ix, iy, iz), self.elevations()[ie], self.azimuths()[ia])

    def neighbours(self, index: GridIndex) -> list[tuple[str, GridIndex]]:
        """Valid one-index moves from ``index`` as ``(label, new_index)``, in :attr:`MOVES` order."""
        out = []
        for label, axis, delta in self.MOVES:
            new = list(index)
            new[axis] += delta
            if axis == 4:
                if self.n_azimuth < 2 or (self.n_azimuth == 2 and delta < 0):
                    continue  # with two azimuths, +1 and -1 reach the same pose: keep one
                new[axis] %= self.n_azimuth
            elif not 0 <= new[axis] < self.shape[axis]:
                continue
            out.append((label, tuple(new)))
        return out

    def camera_centre(self, index: GridIndex) -> np.ndarray:
        return self.position(*index[:3])

    def state_key(self, index: GridIndex) -> Hashable:
        return tuple(index)

    def position_key(self, index: GridIndex) -> Hashable:
        return tuple(int(i) for i in index[:3])

    @property
    def max_move_length(self) -> float:
        return float(np.max(self.step))

    @property
    def can_rotate(self) -> bool:
        return self.n_elevation * self.n_azimuth > 1

    def snap(self, T_wc: np.ndarray) -> GridIndex:
        """The grid pose closest to ``T_wc`` (position by cell, then nearest elevation and azimuth)."""
        T = np.asarray(T_wc, dtype=np.float64)
        cell = np.floor((T[:3, 3] - np.asarray(self.camera_box.min)) / self.step).astype(int)
        cell = np.clip(cell, 0, np.array([self.nx, self.ny, self.nz]) - 1)
        elevation, azimuth = angles_from_pose(T)
        ie = int(np.argmin(np.abs(self.elevations() - elevation)))
        diff = np.abs((self.azimuths() - azimuth + math.pi) % (2 * math.pi) - math.pi)
        ia = int(np.argmin(diff))
        return (int(cell[0]), int(cell[1]), int(cell[2]), ie, ia)


class PlanarSpace(RobotSpace):
    """A wheeled robot: camera at a fixed height and pitch, state (x, y, yaw); actions forward by
    ``step`` metres, turn left / right by ``turn_deg``, and with ``arcs`` also turn-and-drive moves
    (turn by ``turn_deg``, then forward by ``step``, as one move). The robot stays inside ``area``."""

    kind: Literal["planar"] = "planar"
    area: Box = Field(description="region the camera centre may occupy; its z range is ignored")
    camera_height: Coordinate = Field(default=1.2, description="camera z, metres")
    pitch_deg: float = Field(default=0.0, gt=-90.0, lt=90.0, description="camera elevation, degrees")
    step: float = Field(default=0.5, gt=0.0, le=MAX_COORDINATE,
                        description="forward move, metres; at most the diagonal of the area")
    turn_deg: float = Field(default=30.0, gt=0.0, le=180.0, description="turn angle, degrees")
    body_bottom: Optional[Coordinate] = Field(
        default=None,
        description="z of the bottom of the robot's body, metres: the body is then a vertical cylinder of the "
        "collision radius from here to that radius above the camera, and only obstacles in that height band block a "
        "move; default: a sphere of the collision radius round the camera centre",
    )

    arcs: bool = Field(
        default=False,
        description="also offer turn_left_forward and turn_right_forward: turn by turn_deg and drive step metres "
        "in one move, so that changing heading while driving costs no step spent turning in place",
    )

    # Every move a planar robot may have; a space without ``arcs`` offers the first three.
    MOVES: ClassVar[tuple[str, ...]] = ("forward", "turn_left", "turn_right", "turn_left_forward", "turn_right_forward")

    @model_validator(mode="after")
    def _body_below_the_camera(self) -> "PlanarSpace":
        if self.body_bottom is not None and not self.body_bottom < self.camera_height:
            raise ValueError(f"body_bottom ({self.body_bottom:g} m) must be below camera_height ({self.camera_height:g} m)")
        return self

    def body_band(self, radius: float) -> Optional[tuple[float, float]]:
        """(bottom, top) z of the cylinder body of ``radius``, or ``None`` for a sphere body."""
        if self.body_bottom is None:
            return None
        return float(self.body_bottom), float(self.camera_height) + float(radius)

    @model_validator(mode="after")
    def _step_fits_the_area(self) -> "PlanarSpace":
        diagonal = float(np.hypot(*self.area.extent[:2]))
        if self.step > diagonal:
            raise ValueError(f"step {self.step:g} m is longer than the diagonal of the area ({diagonal:g} m): "
                             "no forward move could stay inside it")
        return self

    @property
    def max_moves(self) -> int:
        return 5 if self.arcs else 3

    @property
    def n_headings(self) -> int:
        """Headings a robot reaches by turning: 360 / turn_deg, rounded up."""
        return max(1, math.ceil(360.0 / self.turn_deg - 1e-9))

    @property
    def n_positions(self) -> int:
        """Positions of a lattice of ``step`` over the area (the states are continuous; this counts those
        the forward moves can tell apart)."""
        nx, ny = (int(e // self.step) + 1 for e in self.area.extent[:2])
        return nx * ny

    @property
    def n_states(self) -> int:
        return self.n_positions * self.n_headings

    @property
    def state_count_explained(self) -> str:
        return f"{self.n_positions:,} positions {self.step:g} m apart x {self.n_headings} headings"

    def camera_span(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.area.min, self.area.max
        return np.array([lo[0], lo[1], self.camera_height]), np.array([hi[0], hi[1], self.camera_height])

    def pose(self, state: PlanarState) -> np.ndarray:
        x, y, yaw = state
        return pose_from_angles((x, y, self.camera_height), math.radians(self.pitch_deg), yaw)

    def inside(self, x: float, y: float) -> bool:
        lo, hi = self.area.min, self.area.max
        return lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1]

    def neighbours(self, state: PlanarState) -> list[tuple[str, PlanarState]]:
        x, y, yaw = state
        turn = math.radians(self.turn_deg)
        out: list[tuple[str, PlanarState]] = []
        fx, fy = x + self.step * math.cos(yaw), y + self.step * math.sin(yaw)
        if self.inside(fx, fy):
            out.append(("forward", (fx, fy, yaw)))
        out.append(("turn_left", (x, y, (yaw + turn) % (2 * math.pi))))
        out.append(("turn_right", (x, y, (yaw - turn) % (2 * math.pi))))
        if self.arcs:
            # Turn first, then drive: the body sweeps the straight segment between the two positions,
            # which is what the planner's and the simulator's collision tests check for any move.
            for label, new_yaw in (("turn_left_forward", yaw + turn), ("turn_right_forward", yaw - turn)):
                ax, ay = x + self.step * math.cos(new_yaw), y + self.step * math.sin(new_yaw)
                if self.inside(ax, ay):
                    out.append((label, (ax, ay, new_yaw % (2 * math.pi))))
        return out

    def camera_centre(self, state: PlanarState) -> np.ndarray:
        return np.array([state[0], state[1], self.camera_height])

    def state_key(self, state: PlanarState) -> Hashable:
        # Rounded: a state reached by different move sequences differs in the last bits.
        x, y, yaw = state
        return (round(x, 6), round(y, 6), round(math.remainder(yaw, 2 * math.pi), 6))

    def position_key(self, state: PlanarState) -> Hashable:
        return (round(float(state[0]), 6), round(float(state[1]), 6))

    @property
    def max_move_length(self) -> float:
        return float(self.step)

    @property
    def can_rotate(self) -> bool:
        return True

    def snap(self, T_wc: np.ndarray) -> PlanarState:
        """(x, y, yaw) of a camera-to-world pose, as it is (the planar state space is continuous)."""
        T = np.asarray(T_wc, dtype=np.float64)
        _, yaw = angles_from_pose(T)
        return (float(T[0, 3]), float(T[1, 3]), yaw)


ActionSpace = Annotated[Union[DroneGridSpace, PlanarSpace], Field(discriminator="kind")]
"""A session's action space on the wire, told apart by ``kind``."""
