"""Live 3-D viewer of an episode on rerun (the optional extra ``magician[viz]``).

Everything is logged on the ``step`` timeline (frame ``k`` of the episode is step ``k``) under the
entity paths of :data:`ENTITY_PATHS`, in the planner's world frame (Z up, metres); the README lists
the same paths and a test reads them back from a recording. ``--viz save:FILE.rrd`` writes a
recording, ``--viz serve[:PORT]`` serves rerun's web viewer on loopback (127.0.0.1 only).

rerun is imported only when a recording is opened, so the simulator runs without it.
"""

from __future__ import annotations

import atexit
import math
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from magician.schemas import Box, Intrinsics, MoveReport, PlanResult, StateReply

TIMELINE = "step"
ENTITY_PATHS: dict[str, str] = {
    "world/camera": "the true camera pose (Transform3D) and its frustum (Pinhole)",
    "world/camera/depth": "the depth frame, metres (DepthImage, every second pixel)",
    "world/trajectory": "the camera centres so far (LineStrips3D)",
    "world/map/points": "the planner's observed surface points, a subsample (Points3D)",
    "world/gaussians": "the Imagined Gaussians: orange where novel, grey where already seen, radius = scale x opacity / 2 (Points3D)",
    "world/plan/beams": "every final beam of the last plan, purple (least gain) to yellow (most) (LineStrips3D)",
    "world/plan/path": "the chosen path of the last plan (LineStrips3D)",
    "coverage": "coverage of the visible surface (Scalars, time series)",
}
"""Every entity a recording holds, and what it shows."""

MAX_VIEWER_POINTS = 30_000
"""Surface-map points asked for per step: enough to see the shape, small enough that a 100-step
recording stays tens of MB."""
MAX_VIEWER_GAUSSIANS = 30_000
"""Imagined Gaussians asked for per step (the daemon subsamples them evenly beyond it)."""
DEPTH_STRIDE = 2
"""Every second pixel of the depth frame is logged (a quarter of the bytes)."""
INSTALL_HINT = "the viewer needs rerun: pip install 'magician[viz]'"


class VizSpecError(ValueError):
    """A ``--viz`` value that is neither ``save:FILE.rrd`` nor ``serve[:PORT]``."""


class VizUnavailable(RuntimeError):
    """rerun is not installed (the ``viz`` extra)."""


@dataclass(frozen=True)
class VizSpec:
    """Where a recording goes: ``kind`` "save" (``path``) or "serve" (web viewer on ``port``, 0: any free)."""

    kind: str
    path: Optional[Path] = None
    port: int = 0


def parse_viz_spec(text: str) -> VizSpec:
    """``save:FILE.rrd`` or ``serve`` / ``serve:PORT``; anything else is a :class:`VizSpecError`."""
    kind, _, rest = text.partition(":")
    if kind == "save":
        if not rest.endswith(".rrd") or len(rest) <= len(".rrd"):
            raise VizSpecError(f"{text!r}: save wants a file ending in .rrd, e.g. save:episode.rrd")
        return VizSpec("save", path=Path(rest))
    if kind == "serve":
        if not rest:
            return VizSpec("serve")
        if not rest.isdigit() or not 1 <= int(rest) <= 65535:
            raise VizSpecError(f"{text!r}: serve takes an optional web port 1..65535, e.g. serve:9090")
        return VizSpec("serve", port=int(rest))
    raise VizSpecError(f"{text!r}: expected save:FILE.rrd (record to a file) or serve[:PORT] "
                       "(rerun's web viewer on loopback)")


def viz_argument(text: str) -> VizSpec:
    """:func:`parse_viz_spec` for argparse's ``type=``: its message becomes the usage error."""
    import argparse

    try:
        spec = parse_viz_spec(text)
        import_rerun()  # a missing extra is a usage error, before any work
    except (VizSpecError, VizUnavailable) as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return spec


def import_rerun():
    """The ``rerun`` module, or :class:`VizUnavailable` saying how to install it."""
    try:
        import rerun
    except ImportError:
        raise VizUnavailable(INSTALL_HINT) from None
    return rerun


class Recording:
    """One rerun recording stream, to a file or to a loopback web viewer that this object runs."""

    def __init__(self, spec: VizSpec, name: str, bounds: Optional[Box] = None):
        rr = import_rerun()
        self.spec = spec
        self.stream = rr.RecordingStream("magician", recording_id=f"{name}-{time.time_ns()}")
        self.server: Optional[subprocess.Popen] = None
        self.url: Optional[str] = None
        if spec.kind == "save":
            spec.path.parent.mkdir(parents=True, exist_ok=True)
            self.stream.save(spec.path)
        else:
            self._serve(spec.port)
        self.stream.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self.stream.send_recording_name(name)
        self.stream.send_blueprint(default_blueprint(bounds))

    def _serve(self, web_port: int) -> None:
        """rerun's own server, bound to 127.0.0.1 (the SDK's serve functions listen on every
        interface); it buffers the recording for viewers that open the page later."""
        from .daemon import free_loopback_port as free_port

        grpc_port, web_port = free_port(), web_port or free_port()
        self.server = subprocess.Popen(
            [rerun_binary(), "--serve-web", "--bind", "127.0.0.1", "--port", str(grpc_port),
             "--web-viewer-port", str(web_port), "--hide-welcome-screen"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None)
        grpc = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
        self.url = f"http://127.0.0.1:{web_port}/?url={grpc}"
        _wait_for_port(grpc_port, self.server)
        atexit.register(self.stop_serving)  # never leave the server behind, whatever ends the run
        self.stream.connect_grpc(grpc)
        print(f"[viz] web viewer: {self.url}", flush=True)

    def close(self) -> None:
        """Flush and end the stream; a served viewer keeps running until :meth:`stop_serving`."""
        self.stream.flush()
        self.stream.disconnect()

    def serve_until_interrupted(self) -> None:
        """Keep a served viewer up until Ctrl-C (a saved recording returns at once)."""
        if self.server is None:
            return
        print(f"[viz] serving the recording at {self.url}; Ctrl-C to stop", flush=True)
        try:
            self.server.wait()
        except KeyboardInterrupt:
            pass
        finally:
            self.stop_serving()

    def stop_serving(self) -> None:
        if self.server is not None and self.server.poll() is None:
            self.server.terminate()
            try:
                self.server.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.server.kill()
                self.server.wait()


def _die_with_parent() -> None:
    """Run in the server's process before rerun starts: the kernel sends it SIGTERM when the thread
    that started it ends, so a run killed by a signal (which skips ``atexit``) leaves no server."""
    import ctypes
    import signal

    PR_SET_PDEATHSIG = 1
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def rerun_binary() -> str:
    """The rerun viewer and server executable of the installed rerun-sdk. Started directly, not
    through its Python wrapper (``rerun``, ``python -m rerun``), so that stopping the process we
    started stops the server."""
    import importlib.util

    spec = importlib.util.find_spec("rerun_cli")
    folder = Path(spec.submodule_search_locations[0]) if spec and spec.submodule_search_locations else None
    for candidate in ([] if folder is None else [folder / "rerun", folder / "rerun.exe",
                                                   folder / "Rerun.app" / "Contents" / "MacOS" / "Rerun"]):
        if candidate.is_file():
            return str(candidate)
    raise VizUnavailable(f"rerun's executable is not in the rerun-sdk install; {INSTALL_HINT}")


def default_blueprint(bounds: Optional[Box] = None, collapse_panels: bool = False):
    """The layout a recording opens with: the 3-D world large, the depth frame and the coverage
    curve beside it; with ``bounds``, the 3-D eye looks at their centre from above a corner;
    ``collapse_panels`` hides the viewer's side and time panels."""
    import rerun.blueprint as rrb

    eye = None
    if bounds is not None:
        lo, hi = np.asarray(bounds.min, dtype=np.float64), np.asarray(bounds.max, dtype=np.float64)
        centre, extent = (lo + hi) / 2, hi - lo
        eye = rrb.EyeControls3D(position=centre + extent * np.array([0.6, -0.8, 0.9]), look_target=centre,
                                eye_up=[0.0, 0.0, 1.0])
    # The depth frame shows in its own view: back-projected into the 3-D one it would hide the rest.
    world = rrb.Spatial3DView(origin="world", name="world", eye_controls=eye,
                              contents=["+ world/**", "- world/camera/depth"])
    side = rrb.Vertical(rrb.Spatial2DView(origin="world/camera/depth", name="depth"),
                        rrb.TimeSeriesView(origin="coverage", name="coverage"))
    return rrb.Blueprint(rrb.Horizontal(world, side, column_shares=[3, 1]), collapse_panels=collapse_panels)


def image_plane_distance(bounds: Box) -> float:
    """How far in front of the camera its frustum is drawn: 5 % of the scene's largest side."""
    return 0.05 * float(np.max(np.asarray(bounds.max) - np.asarray(bounds.min)))


def _wait_for_port(port: int, process: subprocess.Popen, timeout: float = 30.0) -> None:
    import socket

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise VizUnavailable(f"rerun's server exited with code {process.returncode} before it listened")
        with socket.socket() as probe:
            if probe.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise VizUnavailable(f"rerun's server did not listen on 127.0.0.1:{port} within {timeout:.0f} s")


def _gain_colours(gains: Sequence[float]) -> np.ndarray:
    """[B, 3] uint8 on a viridis-like ramp: purple for the least gain, green, yellow for the most."""
    g = np.asarray(gains, dtype=np.float64)
    t = (g - g.min()) / (np.ptp(g) or 1.0) if len(g) else g
    ramp = np.array([[68.0, 1.0, 84.0], [33.0, 145.0, 140.0], [253.0, 231.0, 37.0]])
    return np.stack([np.interp(t, [0.0, 0.5, 1.0], ramp[:, c]) for c in range(3)], axis=-1).astype(np.uint8)


class RerunLog:
    """The entities of :data:`ENTITY_PATHS`, logged from plain arrays (live, replay and the attached viewer)."""

    def __init__(self, recording: Recording):
        self.rr = import_rerun()
        self.stream = recording.stream
        self.trajectory: list[np.ndarray] = []

    def at(self, step: int) -> None:
        self.stream.set_time(TIMELINE, sequence=step)

    def camera(self, pose: np.ndarray, intrinsics: Intrinsics, depth: Optional[np.ndarray] = None,
               image_plane_m: float = 1.0) -> None:
        """The camera at ``pose`` [4, 4] (OpenCV camera-to-world), its frustum, its depth frame."""
        rr, pose = self.rr, np.asarray(pose, dtype=np.float64)
        self.stream.log("world/camera", rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
        s = DEPTH_STRIDE if depth is not None else 1
        K = intrinsics.K / s
        K[2, 2] = 1.0
        width, height = math.ceil(intrinsics.width / s), math.ceil(intrinsics.height / s)
        self.stream.log("world/camera", rr.Pinhole(image_from_camera=K, resolution=[width, height],
                                                   camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=image_plane_m))
        if depth is not None:
            d = np.asarray(depth, dtype=np.float32)[::s, ::s]
            self.stream.log("world/camera/depth", rr.DepthImage(np.where(np.isfinite(d), d, 0.0), meter=1.0))
        self.trajectory.append(pose[:3, 3].copy())
        self.stream.log("world/trajectory", rr.LineStrips3D([np.array(self.trajectory)], colors=[[20, 20, 20]],
                                                            radii=[-2.0]))

    def coverage(self, value: float) -> None:
        self.stream.log("coverage", self.rr.Scalars(float(value)))

    def state(self, reply: StateReply) -> None:
        """The surface map and the Imagined Gaussians of a ``state`` reply (those it holds)."""
        rr = self.rr
        if reply.map_points is not None:
            self.stream.log("world/map/points", rr.Points3D(reply.map_points, colors=[[70, 100, 150]], radii=[-1.5]))
        if reply.gaussian_means is not None:
            novel = np.asarray(reply.gaussian_novelty) > 0.5
            colours = np.where(novel[:, None], np.array([[255, 140, 0]], np.uint8), np.array([[150, 150, 150]], np.uint8))
            # Half the standard deviation: the balls show where the mass is and leave the map visible.
            radii = 0.5 * (reply.gaussian_scale or 0.0) * np.asarray(reply.gaussian_opacities, dtype=np.float32)
            self.stream.log("world/gaussians", rr.Points3D(reply.gaussian_means, colors=colours, radii=radii))

    def plan(self, start: np.ndarray, path: np.ndarray, beams: Sequence[tuple[np.ndarray, float]]) -> None:
        """A plan from ``start`` [3]: its chosen ``path`` [N, 3] and its final ``beams`` ([M, 3], gain)."""
        rr, start = self.rr, np.asarray(start, dtype=np.float64).reshape(1, 3)
        strips = [np.concatenate([start, np.asarray(b, dtype=np.float64).reshape(-1, 3)]) for b, _ in beams]
        self.stream.log("world/plan/beams", rr.LineStrips3D(strips, colors=_gain_colours([g for _, g in beams]),
                                                            radii=[-4.0]))
        self.stream.log("world/plan/path", rr.LineStrips3D([np.concatenate([start, np.asarray(path).reshape(-1, 3)])],
                                                           colors=[[255, 40, 40]], radii=[-6.0]))


def plan_lines(plan: PlanResult) -> tuple[np.ndarray, list[tuple[np.ndarray, float]]]:
    """A plan's path [N, 3] and its beams' camera centres with their gains."""
    path = np.asarray(plan.poses)[:, :3, 3]
    beams = [(np.asarray(b.poses)[:, :3, 3], float(b.gain)) for b in plan.beams or ()]
    return path, beams


class EpisodeRecorder:
    """An :class:`~magician.simulator.episode.EpisodeObserver` that logs the episode to rerun.

    Each frame logs the camera, the depth, the trajectory, the coverage and (from the session's
    ``state``) the surface map and the Imagined Gaussians a plan made now would use; each plan
    logs its path and, when the episode asks for them (``EpisodeConfig.return_beams``), its beams.
    """

    def __init__(self, recording: Recording, image_plane_m: float = 1.0):
        self.recording = recording
        self.log = RerunLog(recording)
        self.image_plane_m = image_plane_m
        self.session = None  # known from the first plan on
        self.sent_pose: Optional[np.ndarray] = None
        self.logged_state: Optional[int] = None

    def on_frame(self, step: int, depth: np.ndarray, pose: np.ndarray, sent_pose: np.ndarray, intrinsics: Intrinsics,
                 coverage: float, last_move: Optional[MoveReport]) -> None:
        self.log.at(step)
        self.log.camera(pose, intrinsics, depth, self.image_plane_m)
        self.log.coverage(coverage)
        self.sent_pose = np.asarray(sent_pose, dtype=np.float64)
        if self.session is not None:
            self._log_state(step)

    def on_plan(self, step: int, plan: PlanResult, session) -> None:
        self.session = session
        self.log.at(step)
        if self.logged_state != step:
            self._log_state(step)
        path, beams = plan_lines(plan)
        self.log.plan(self.sent_pose[:3, 3], path, beams)

    def _log_state(self, step: int) -> None:
        self.log.state(self.session.state(include_points=True, max_points=MAX_VIEWER_POINTS,
                                          include_gaussians=True, max_gaussians=MAX_VIEWER_GAUSSIANS))
        self.logged_state = step

    def close(self) -> None:
        self.recording.close()


def open_episode_viz(spec: Optional[VizSpec], scene, name: str) -> Optional[EpisodeRecorder]:
    """The live viewer of an episode on ``scene`` for ``--viz SPEC`` (``None`` without one)."""
    if spec is None:
        return None
    bounds = scene.spec.bounds
    return EpisodeRecorder(Recording(spec, name, bounds=bounds), image_plane_distance(bounds))


def recorded_entities(path: str | Path) -> dict[str, set[str]]:
    """Entity path (without the leading "/") -> the archetypes logged there, in the recording of the
    ``.rrd`` file ``path``, read with rerun's own reader."""
    import_rerun()
    from rerun.chunk import RrdReader

    entities: dict[str, set[str]] = {}
    for column in RrdReader(path).store().schema().component_columns():
        if not column.is_property:
            entities.setdefault(column.entity_path.lstrip("/"), set()).add(column.archetype or "")
    return entities
