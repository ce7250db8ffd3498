"""A session's whole life over real Zenoh: create, observe, plan, state, reset, close; and how the
client sees a planner that is absent, frozen or stopped."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from magician.client import (
    FailedPrecondition,
    InvalidArgument,
    PlannerClient,
    PlannerTimeout,
    PlannerUnavailable,
    SessionNotFound,
)
from magician.schemas import DroneGridSpace, PlanStatus


def test_health_reports_planner_device_and_strategies(client, daemon):
    health = client.health()
    assert health.status == "ok"
    assert health.planner == daemon.planner
    assert health.device == "cpu"
    assert "random" in health.strategies


def test_created_session_is_listed_with_its_label(client, small_spec):
    with client.create_session(small_spec(label="listed")) as session:
        listed = {info.session_id: info for info in client.list_sessions()}
        assert listed[session.id].label == "listed"
        assert listed[session.id].n_frames == 0
    assert session.id not in {info.session_id for info in client.list_sessions()}


def test_client_chosen_session_id_is_kept_and_duplicate_refused(client, small_spec):
    with client.create_session(small_spec(), session_id="chosen-id") as session:
        assert session.id == "chosen-id"
        with pytest.raises(FailedPrecondition, match="already in use"):
            client.create_session(small_spec(), session_id="chosen-id")


def test_observe_grows_the_map(client, small_spec, frame):
    spec = small_spec()
    with client.create_session(spec) as session:
        depth, pose = frame(spec, 5.0)
        first = session.observe(depth, pose)
        assert first.integrated and first.n_frames == 1
        assert first.n_valid_pixels == depth.size
        assert first.n_map_points > 0
        depth, pose = frame(spec, 7.0)
        second = session.observe(depth, pose)
        assert second.n_frames == 2
        assert second.n_map_points > first.n_map_points


def test_repeated_seq_is_acknowledged_but_not_integrated_twice(client, small_spec, frame):
    spec = small_spec()
    with client.create_session(spec) as session:
        depth, pose = frame(spec)
        first = session.observe(depth, pose, seq=7)
        again = session.observe(frame(spec, 9.0)[0], pose, seq=7)
        assert again.seq == 7 and not again.integrated
        assert again.n_frames == first.n_frames == 1
        assert again.n_map_points == first.n_map_points


def test_plan_before_any_observe_is_failed_precondition(client, small_spec):
    with client.create_session(small_spec()) as session:
        with pytest.raises(FailedPrecondition, match="at least one observe"):
            session.plan()


def _grid_index(space: DroneGridSpace, pose: np.ndarray) -> tuple[int, ...]:
    index = space.snap(pose)
    np.testing.assert_allclose(space.pose(index), pose, atol=1e-9)  # the pose is exactly a grid pose
    return index


def test_random_plan_on_drone_grid_takes_horizon_single_steps_inside_the_box(client, small_spec, frame):
    spec = small_spec()
    space = spec.action_space
    with client.create_session(spec) as session:
        depth, pose = frame(spec)
        session.observe(depth, pose)
        plan = session.plan()
    assert plan.status == PlanStatus.OK and plan.strategy == "random"
    assert plan.poses.shape == (spec.params.horizon, 4, 4) and len(plan.actions) == spec.params.horizon
    assert plan.gains == [0.0] * spec.params.horizon
    assert plan.execute_steps == spec.params.execute_steps
    assert "search" in plan.stats.stage_times_s
    previous = space.snap(pose)
    for T, action in zip(plan.poses, plan.actions):
        assert spec.action_space.camera_box.contains(T[:3, 3])
        index = _grid_index(space, T)
        assert (action, index) in space.neighbours(previous)  # exactly one index moved by one step
        previous = index


def test_random_plan_on_planar_space_follows_its_moves(client, small_spec, frame):
    spec = small_spec("planar")
    space = spec.action_space
    with client.create_session(spec) as session:
        depth, pose = frame(spec)
        session.observe(depth, pose)
        plan = session.plan(horizon=4)
    assert plan.status == PlanStatus.OK and len(plan.actions) == 4
    state = space.snap(pose)
    for T, action in zip(plan.poses, plan.actions):
        moves = dict(space.neighbours(state))
        assert action in moves
        np.testing.assert_allclose(T, space.pose(moves[action]), atol=1e-9)
        assert space.inside(T[0, 3], T[1, 3])
        state = moves[action]


def test_plan_overrides_apply_to_one_call(client, small_spec, frame):
    spec = small_spec()
    with client.create_session(spec) as session:
        session.observe(*frame(spec))
        short = session.plan(horizon=3, execute_steps=2, return_beams=True)
        default = session.plan()
    assert len(short.actions) == 3 and short.execute_steps == 2
    assert short.beams is not None and short.beams[0].actions == short.actions
    assert len(default.actions) == spec.params.horizon and default.beams is None
    assert (short.plan_index, default.plan_index) == (0, 1)


def _plans(client, spec, frame, n_plans=3):
    with client.create_session(spec) as session:
        session.observe(*frame(spec))
        return [session.plan() for _ in range(n_plans)]


def test_same_seed_and_frames_give_identical_plans(client, small_spec, frame):
    a = _plans(client, small_spec(seed=42), frame)
    b = _plans(client, small_spec(seed=42), frame)
    c = _plans(client, small_spec(seed=43), frame)
    assert [p.actions for p in a] == [p.actions for p in b]
    for pa, pb in zip(a, b):
        np.testing.assert_array_equal(pa.poses, pb.poses)
    assert [p.actions for p in a] != [p.actions for p in c]


def test_state_reports_counters_pose_and_points(client, small_spec, frame):
    spec = small_spec()
    with client.create_session(spec) as session:
        depth, pose = frame(spec)
        observed = session.observe(depth, pose, seq=3)
        session.plan()
        state = session.state(include_points=True)
        light = session.state()
    assert (state.n_frames, state.n_plans, state.last_seq) == (1, 1, 3)
    assert state.spec == spec
    np.testing.assert_array_equal(state.current_pose, pose)
    assert state.map_points.shape == (observed.n_map_points, 3) and state.map_points.dtype == np.float32
    assert spec.bounds.contains(state.map_points).all()
    assert light.map_points is None and light.n_map_points == observed.n_map_points


def test_reset_forgets_frames_and_replays_the_seed(client, small_spec, frame):
    spec = small_spec()
    with client.create_session(spec) as session:
        session.observe(*frame(spec))
        before = session.plan()
        session.reset()
        state = session.state()
        assert (state.n_frames, state.n_plans, state.n_map_points, state.last_seq) == (0, 0, 0, None)
        with pytest.raises(FailedPrecondition):
            session.plan()
        session.observe(*frame(spec), seq=0)  # seqs are forgotten too
        after = session.plan()
    assert after.actions == before.actions


def test_closed_session_is_not_found(client, small_spec):
    session = client.create_session(small_spec())
    closed = session.close()
    assert closed.session_id == session.id
    with pytest.raises(SessionNotFound):
        session.state()
    with pytest.raises(SessionNotFound):
        session.close()


def test_attach_to_existing_session_continues_its_seq(client, small_spec, frame):
    spec = small_spec()
    with client.create_session(spec) as session:
        session.observe(*frame(spec), seq=11)
        attached = client.session(session.id, session.token)
        assert attached.spec == spec and attached.next_seq == 12
        reply = attached.observe(*frame(spec, 6.0))
        assert reply.seq == 12 and reply.integrated
    with pytest.raises(SessionNotFound):
        client.session("no-such-session", "x")


def test_client_refuses_an_invalid_request_before_sending(client, small_spec, frame):
    spec = small_spec()
    with client.create_session(spec) as session:
        depth, pose = frame(spec)
        with pytest.raises(InvalidArgument, match="not sent"):
            session.observe(depth[:10], pose)
        with pytest.raises(InvalidArgument, match="not sent"):
            session.plan(horizon=2, execute_steps=3)
        assert session.state().n_frames == 0


def test_no_daemon_on_the_endpoint_is_unavailable_immediately(unused_endpoint):
    with PlannerClient(unused_endpoint, planner="nobody", timeout=5.0) as lonely:
        assert not lonely.is_ready
        with pytest.raises(PlannerUnavailable, match="not reachable"):
            lonely.health()
        with pytest.raises(PlannerUnavailable, match="did not announce"):
            lonely.wait_until_ready(timeout=0.3)


def test_frozen_daemon_times_out_and_stopped_daemon_exits_cleanly(spawn_daemon):
    """SIGSTOP freezes the planner (PlannerTimeout), SIGCONT revives it, SIGTERM stops it: exit
    code 0, the liveliness token goes away and nothing was written to stdout."""
    own = spawn_daemon("lifecycle")
    with PlannerClient(own.endpoint, planner=own.planner, timeout=5.0) as c:
        c.wait_until_ready(timeout=10.0)
        own.process.send_signal(signal.SIGSTOP)
        try:
            with pytest.raises(PlannerTimeout):
                c.health(timeout=0.5)
        finally:
            own.process.send_signal(signal.SIGCONT)
        assert c.health().planner == own.planner
        assert own.stop() == 0
        deadline = time.monotonic() + 5.0
        while c.is_ready and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not c.is_ready
        with pytest.raises(PlannerUnavailable):
            c.health()
    assert "ready" in own.stderr and "closed" in own.stderr
    assert own.stdout == ""


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_cuda_device_without_cuda_exits_with_code_2():
    result = subprocess.run(
        [sys.executable, "-m", "magician.service", "--device", "cuda", "--listen", "tcp/127.0.0.1:0"],
        capture_output=True, text=True, timeout=60,
    )
    assert result.returncode == 2
    assert "torch.cuda.is_available() is False" in result.stderr
    assert "--device cpu or auto" in result.stderr


def test_zenoh_config_file_replaces_the_defaults_and_flags_apply_on_top(tmp_path):
    from magician.service.server import ServiceConfig, zenoh_config

    defaults = zenoh_config(ServiceConfig())
    assert json.loads(defaults.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(defaults.get_json("transport/shared_memory/enabled")) is False
    assert json.loads(defaults.get_json("scouting/multicast/enabled")) is False

    path = tmp_path / "zenoh.json5"
    path.write_text('{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:7999"] }, /* user file */ }')
    from_file = zenoh_config(ServiceConfig(zenoh_config=str(path)))
    assert json.loads(from_file.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7999"]
    assert json.loads(from_file.get_json("scouting/multicast/enabled")) is not False  # zenoh's default, not ours
    overridden = zenoh_config(ServiceConfig(zenoh_config=str(path), listen=["tcp/127.0.0.1:7998"]))
    assert json.loads(overridden.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7998"]


def test_plan_without_any_move_is_no_free_move_not_an_error(client, small_spec, frame):
    spec = small_spec()
    depth, _ = frame(spec)
    single = DroneGridSpace(camera_box=spec.bounds, nx=1, ny=1, nz=1, n_elevation=1, n_azimuth=1)
    spec = small_spec(action_space=single)
    with client.create_session(spec) as session:
        session.observe(depth, single.pose((0, 0, 0, 0, 0)))
        plan = session.plan()
    assert plan.status == PlanStatus.NO_FREE_MOVE and "no move" in plan.reason
    assert plan.poses.shape == (0, 4, 4) and plan.actions == [] and plan.execute_steps == 0
