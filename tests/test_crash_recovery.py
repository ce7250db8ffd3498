"""Crashes and restarts (issue 13 §4-6): a planner killed with SIGKILL in the middle of an episode and
restarted on the same ``--state-dir`` finishes the episode, through the SDK's retries, exactly as
if nothing had happened; a corrupt journal tail is survived; two planners behind one
``PlannerPool`` share the sessions, and killing one leaves the other's alone."""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from magician.client import PlannerClient, PlannerPool, PlannerUnavailable
from magician.simulator import daemon as service_process
from magician.simulator.episode import EpisodeConfig, run_episode
from magician.simulator.ground_truth import visible_surface
from magician.simulator.scenes import load_scene


class Planner:
    """A daemon on a fixed endpoint that can be killed and started again there."""

    def __init__(self, endpoint: str, name: str, log_dir: Path, *args: str):
        self.endpoint, self.name, self.log_dir, self.args = endpoint, name, log_dir, args
        self.process = None
        self.starts = 0
        log_dir.mkdir(parents=True, exist_ok=True)

    def start(self) -> "Planner":
        self.process = service_process.start_daemon(self.endpoint, self.name, "cpu", self.log_dir / f"log{self.starts}.txt",
                                                    extra_args=self.args)
        self.starts += 1
        with PlannerClient(self.endpoint, planner=self.name, timeout=5.0, retry_s=0) as probe:
            service_process.wait_until_ready(probe, 60.0, self.process)
        return self

    def kill(self) -> None:
        self.process.send_signal(signal.SIGKILL)
        self.process.wait()

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            service_process.stop_daemon(self.process)

    def log(self, start: int = -1) -> str:
        return (self.log_dir / f"log{start % self.starts}.txt").read_text(errors="replace")


def reconnected(client: PlannerClient, timeout: float = 30.0) -> str:
    """Wait until ``client`` reaches its planner again (after a restart); its boot id."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return client.health(timeout=2.0).boot_id
        except PlannerUnavailable:
            assert time.monotonic() < deadline, "the client did not reach the restarted planner"
            time.sleep(0.1)


def plans_served(client: PlannerClient) -> int:
    try:
        return client.metrics(timeout=2.0).served.get("plan", 0)
    except PlannerUnavailable:
        return 0


@pytest.fixture
def planners(tmp_path):
    made: list[Planner] = []

    def make(name: str, *args: str) -> Planner:
        made.append(Planner(service_process.loopback_endpoint(), name, tmp_path / f"{name}-{len(made)}", *args))
        return made[-1]

    yield make
    for p in made:
        p.stop()


@pytest.fixture(scope="module")
def castle(tmp_path_factory):
    scene = load_scene("castle")
    return scene, visible_surface(scene, cache_dir=tmp_path_factory.mktemp("gt"), progress=False)


def test_kill_9_mid_episode_and_a_restart_on_the_same_state_dir_finish_the_same_episode(planners, tmp_path, castle):
    scene, gt = castle
    config = EpisodeConfig(steps=8, seed=5, strategy="magician")
    planner = planners("crash", "--state-dir", str(tmp_path / "state")).start()
    with PlannerClient(planner.endpoint, planner=planner.name, timeout=60.0, retry_s=90.0) as client:
        reference = run_episode(client, scene, gt, config, progress=False)

        killed = threading.Event()

        def kill_after_three_plans() -> None:
            while plans_served(client) < 3:
                time.sleep(0.01)
            planner.kill()
            killed.set()
            planner.start()

        # the reference episode's plans count too: a fresh planner process for the crashed episode
        planner.stop()
        planner.start()
        reconnected(client)
        killer = threading.Thread(target=kill_after_three_plans, daemon=True)
        killer.start()
        crashed = run_episode(client, scene, gt, config, progress=False)
        killer.join(120)
    assert killed.is_set() and planner.starts == 3
    assert "sessions restored" in planner.log()
    assert crashed.coverage == reference.coverage
    assert crashed.actions == reference.actions
    assert np.array_equal(np.asarray(crashed.poses), np.asarray(reference.poses))


def test_a_restart_without_a_state_dir_says_the_planner_restarted(planners, small_spec, frame):
    planner = planners("amnesic").start()
    with PlannerClient(planner.endpoint, planner=planner.name, timeout=10.0, retry_s=30.0) as client:
        spec = small_spec()
        session = client.create_session(spec)
        session.observe(*frame(spec))
        boot = client.health().boot_id
        planner.kill()
        planner.start()
        reconnected(client)
        with pytest.raises(Exception) as lost:
            session.observe(*frame(spec, 6.0))
        assert lost.value.code.value == "not_found"
        assert "restarted" in str(lost.value) and "--state-dir" in str(lost.value)
        assert lost.value.details["boot_id"] != boot


def test_a_corrupt_journal_tail_is_dropped_and_the_session_restored(planners, tmp_path, small_spec, frame):
    state_dir = tmp_path / "state"
    planner = planners("torn", "--state-dir", str(state_dir)).start()
    spec = small_spec()
    with PlannerClient(planner.endpoint, planner=planner.name, timeout=10.0, retry_s=0) as client:
        session = client.create_session(spec, session_id="torn-1")
        for i in range(3):
            session.observe(*frame(spec, 5.0 + i))
        planner.kill()
        segments = sorted((state_dir / "sessions" / "torn-1").glob("*.log"))
        assert segments, list((state_dir / "sessions" / "torn-1").iterdir())
        with open(segments[-1], "r+b") as f:  # a torn last record: its tail bytes never reached the disk
            f.seek(0, 2)
            f.truncate(f.tell() - 7)
        planner.start()
        reconnected(client)
        restored = client.session("torn-1", session.token)
        state = restored.state()
        assert state.n_frames == 2 and state.last_seq == 1
        assert restored.observe(*frame(spec, 9.0), seq=2).integrated  # the lost frame is sent again
    assert "journal" in planner.log().lower() and "dropp" in planner.log().lower()


def test_two_planners_behind_one_pool_share_sessions_and_one_dying_spares_the_other(planners, small_spec, frame):
    a = planners("pool-a").start()
    b = planners("pool-b").start()
    spec = small_spec()
    with PlannerPool([a.endpoint, b.endpoint], timeout=10.0, retry_s=2.0) as pool:
        assert pool.wait_for(2, timeout=30.0) == ["pool-a", "pool-b"]
        sessions = [pool.create_session(spec) for _ in range(4)]
        by_planner = {name: [s for s in sessions if s.client.planner == name] for name in ("pool-a", "pool-b")}
        assert [len(v) for v in by_planner.values()] == [2, 2]
        for s in sessions:
            s.observe(*frame(spec))
        a.kill()
        for s in by_planner["pool-b"]:
            assert s.observe(*frame(spec, 6.0)).integrated
            assert s.plan(timeout=30.0).status.value in ("ok", "explored", "no_free_move")
        for s in by_planner["pool-a"]:
            with pytest.raises(PlannerUnavailable, match="gave up"):
                s.observe(*frame(spec, 6.0))
        assert pool.wait_for(1) == ["pool-b"]
        assert pool.create_session(spec).client.planner == "pool-b"
