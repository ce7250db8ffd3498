"""The session journal (issue 13 §4): a journaled session, recovered and restored in a new process's
place, plans exactly as the session that was never interrupted; torn and corrupt tails are dropped
with a warning; snapshots replace the records before them; files are private to the daemon."""

from __future__ import annotations

import copy
import logging
import os
import stat
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from magician.schemas import (
    Box, DroneGridSpace, Intrinsics, ObserveRequest, PlannerOptions, PlanParams, SessionSpec, pack, unpack,
)
from magician.service import journal as journal_module
from magician.service.journal import JournalStore, restore
from magician.service.journal_records import decode_update, decode_value, encode_update, encode_value, read_frames
from magician.service.session_view import PlanUpdate
from magician.service.occupancy import create_occupancy
from magician.service.session_state import SessionState
from magician.service.strategies import STRATEGIES
from magician.simulator.sensor import DepthSensor

K = Intrinsics.from_vertical_fov(64, 48)
BOX = Box(min=(-10.0, -10.0, 0.0), max=(10.0, 10.0, 20.0))
RANGE = 30.0
N_STEPS = 6  # observe + plan pairs journaled; the 7th pair is "the next plan"


def block_scene() -> trimesh.Trimesh:
    block = trimesh.creation.box(extents=(4.0, 6.0, 5.0)).apply_translation((5.0, 0.0, 2.5))
    ground = trimesh.creation.box(extents=(40.0, 40.0, 0.2)).apply_translation((0.0, 0.0, -0.1))
    return trimesh.util.concatenate([block, ground])


def make_spec(occupancy: str, strategy: str = "magician") -> SessionSpec:
    space = DroneGridSpace(camera_box=Box(min=(-8.0, -8.0, 1.0), max=(8.0, 8.0, 12.0)), nx=5, ny=5, nz=3)
    return SessionSpec(bounds=BOX, action_space=space, sensor_intrinsics=K, sensor_range=RANGE, strategy=strategy,
                       seed=3, params=PlanParams(horizon=3, beam_width=3),
                       planner=PlannerOptions(proxy_density=0.1, occupancy=occupancy))


def build(header: dict) -> SessionState:
    """What the dispatcher's factory does: a fresh session from the journal header."""
    spec = SessionSpec.model_validate(header["spec"])
    return SessionState(header["session_id"], spec, torch.device("cpu"), STRATEGIES[spec.strategy],
                        create_occupancy(spec.planner))


def header_of(session: SessionState) -> dict:
    return {"session_id": session.session_id, "token": "s3cret-token", "spec": session.spec.model_dump(mode="json"),
            "created_at": session.created_at}


def observe(session: SessionState, payload: bytes) -> None:
    session.integrate(ObserveRequest.model_validate(unpack(payload)))


def plan(session: SessionState):
    """Plan and apply, as SessionState.plan does, keeping the update for the journal."""
    outcome = session.strategy(session.view(), session.spec.params, False)
    session.apply(outcome.update)
    return outcome


CACHES = ("state.map.thinned_voxels",)
"""Caches a replay fills only when it plans (a pure function of the map, rebuilt on demand)."""


def assert_same(a, b, path: str = "state") -> None:
    """Recursive exact equality of two state dicts (tensors bit for bit, NaN == NaN), caches aside."""
    if path in CACHES:
        return
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and a.shape == b.shape, path
        assert torch.equal(a.cpu(), b.cpu()) or (a.is_floating_point() and torch.equal(a.isnan(), b.isnan()) and
                                                 torch.equal(a.nan_to_num(), b.nan_to_num())), path
    elif isinstance(a, dict):
        assert set(a) == set(b), f"{path}: keys {sorted(a)} != {sorted(b)}"
        for key in a:
            assert_same(a[key], b[key], f"{path}.{key}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{path}[{i}]")
    else:
        assert a == b, f"{path}: {a!r} != {b!r}"


def frozen_state(session: SessionState) -> dict:
    """A copy: a CPU session's state_dict shares the tensors the next frame updates in place."""
    return copy.deepcopy(session.state_dict())


def assert_same_plan(got, want) -> None:
    assert got.status == want.status and got.actions == want.actions
    assert np.array_equal(got.poses, want.poses)
    assert got.gains == want.gains  # exactly, not approximately


@dataclass
class Episode:
    """One live session journaled twice (without and with snapshots), and what it did next."""

    plain: Path  # state_dir of a store that never snapshots
    snapshotted: Path  # state_dir of a store with snapshot_every=5: snapshots after records 5 and 10 of 12
    end_state: dict  # the live session's state_dict after the journaled steps
    before_last_plan: dict  # ... and just before the last journaled plan was applied
    last_reply: bytes
    next_payload: bytes  # the next frame, never journaled
    next_plan: object  # the plan the live session made after it


@pytest.fixture(scope="module", params=["geometric", "learned"])
def episode(request, tmp_path_factory) -> Episode:
    root = tmp_path_factory.mktemp(f"episode-{request.param}")
    live = SessionState("s1", make_spec(request.param), torch.device("cpu"), STRATEGIES["magician"],
                        create_occupancy(make_spec(request.param).planner))
    journals = [JournalStore(root / "plain", snapshot_every=1000).create("s1", header_of(live)),
                JournalStore(root / "snap", snapshot_every=5).create("s1", header_of(live))]
    sensor = DepthSensor(block_scene(), K, max_range=RANGE)
    pose = live.spec.action_space.pose((1, 2, 1, 2, 0))
    for seq in range(N_STEPS):
        payload = pack(ObserveRequest(seq=seq, depth=sensor.render(pose), pose=pose))
        observe(live, payload)
        for j in journals:
            j.observe(payload)
            j.maybe_snapshot(live)
        before_last_plan = frozen_state(live)
        outcome = plan(live)
        reply = pack(outcome.result)
        for j in journals:
            j.plan(outcome.update, f"req-{seq}", reply)
            j.maybe_snapshot(live)
        pose = outcome.result.poses[0]
    for j in journals:
        j.detach()
    end_state = frozen_state(live)
    next_payload = pack(ObserveRequest(seq=N_STEPS, depth=sensor.render(pose), pose=pose))
    observe(live, next_payload)
    return Episode(root / "plain", root / "snap", end_state, before_last_plan, reply, next_payload, plan(live).result)


def recover_one(state_dir: Path, **options):
    (recovered,) = JournalStore(state_dir, **options).recover()
    return recovered


def last_segment(state_dir: Path, session_id: str = "s1") -> Path:
    return sorted((state_dir / "sessions" / session_id).glob("journal-*.log"))[-1]


# ------------------------------------------------------------------ replay equals the uninterrupted session


def test_a_restored_session_plans_exactly_as_the_uninterrupted_one(episode):
    recovered = recover_one(episode.plain)
    assert recovered.snapshot is None and len(recovered.records) == 2 * N_STEPS
    session, last = restore(recovered, build)
    assert_same(session.state_dict(), episode.end_state)  # counters, last_seq, rng state, map, proxies, occupancy
    assert session.n_frames == N_STEPS and session.n_plans == N_STEPS and session.last_seq == N_STEPS - 1
    assert last == (f"req-{N_STEPS - 1}", episode.last_reply)
    observe(session, episode.next_payload)
    assert_same_plan(plan(session).result, episode.next_plan)


def test_a_snapshot_and_the_records_after_it_restore_the_same_session(episode):
    recovered = recover_one(episode.snapshotted)
    assert recovered.snapshot is not None and len(recovered.records) == 2
    files = sorted(p.name for p in (episode.snapshotted / "sessions" / "s1").iterdir())
    assert sum(name.startswith("snapshot-") for name in files) == 1  # the older ones were replaced
    assert sum(name.startswith("journal-") for name in files) == 1
    session, last = restore(recovered, build)
    assert_same(session.state_dict(), episode.end_state)
    assert last == (f"req-{N_STEPS - 1}", episode.last_reply)
    observe(session, episode.next_payload)
    assert_same_plan(plan(session).result, episode.next_plan)


def test_restoring_twice_from_one_recovery_gives_the_same_session(episode):
    """Loading a snapshot copies its tensors: the first session's frames do not leak into the second."""
    recovered = recover_one(episode.snapshotted)
    first, _ = restore(recovered, build)
    observe(first, episode.next_payload)
    second, _ = restore(recovered, build)
    assert_same(second.state_dict(), episode.end_state)


# ------------------------------------------------------------------ damaged tails


@pytest.fixture
def damaged_copy(episode, tmp_path):
    """A copy of the plain journal, to damage."""
    import shutil

    shutil.copytree(episode.plain, tmp_path / "state")
    return tmp_path / "state"


def test_a_torn_tail_is_dropped_with_a_warning_and_the_session_restored_as_before_it(episode, damaged_copy, caplog):
    segment = last_segment(damaged_copy)
    size = segment.stat().st_size
    last_record_at = size - 8 - len(read_frames(segment)[0][-1])
    os.truncate(segment, size - 5)
    with caplog.at_level(logging.WARNING, logger="magician.service.journal"):
        recovered = recover_one(damaged_copy)
    (warning,) = [r.getMessage() for r in caplog.records if "torn" in r.getMessage()]
    assert str(segment) in warning and f"at byte {last_record_at};" in warning
    assert recovered.damaged and len(recovered.records) == 2 * N_STEPS - 1
    session, last = restore(recovered, build)
    assert_same(session.state_dict(), episode.before_last_plan)
    assert last == (f"req-{N_STEPS - 2}", recovered.records[-2]["reply"])


def test_a_flipped_byte_in_the_last_record_is_dropped_with_a_warning(episode, damaged_copy, caplog):
    segment = last_segment(damaged_copy)
    data = bytearray(segment.read_bytes())
    data[-20] ^= 0x40  # inside the last record's body
    segment.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING, logger="magician.service.journal"):
        recovered = recover_one(damaged_copy)
    assert any(segment.name in r.getMessage() and "crc32" in r.getMessage() for r in caplog.records)
    assert len(recovered.records) == 2 * N_STEPS - 1
    session, _ = restore(recovered, build)
    assert_same(session.state_dict(), episode.before_last_plan)


def test_corruption_in_the_middle_drops_everything_after_it(episode, damaged_copy, caplog):
    segment = last_segment(damaged_copy)
    data = bytearray(segment.read_bytes())
    data[12] ^= 0x01  # inside the first record
    segment.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING, logger="magician.service.journal"):
        recovered = recover_one(damaged_copy)
    assert recovered.records == [] and "at byte 0;" in caplog.text
    session, _ = restore(recovered, build)
    assert session.n_frames == 0


def test_a_damaged_journal_reopens_on_a_fresh_snapshot_so_new_records_are_kept(episode, damaged_copy):
    segment = last_segment(damaged_copy)
    os.truncate(segment, segment.stat().st_size - 5)
    store = JournalStore(damaged_copy)
    (recovered,) = store.recover()
    session, _ = restore(recovered, build)
    journal = store.reopen(recovered, session)
    assert not segment.exists()  # superseded by the snapshot, together with its bad tail
    journal.observe(episode.next_payload)
    journal.detach()
    (again,) = store.recover()
    assert not again.damaged and again.snapshot is not None and [r["kind"] for r in again.records] == ["observe"]
    restored, _ = restore(again, build)
    assert restored.n_frames == N_STEPS + 1 and restored.n_plans == N_STEPS - 1


# ------------------------------------------------------------------ reset, close, reopen


def wall_payload(session: SessionState, seq: int, distance: float = 6.0) -> bytes:
    depth = np.full((K.height, K.width), distance, np.float32)
    pose = session.spec.action_space.pose((2, 2, 1, 2, seq % 10))
    return pack(ObserveRequest(seq=seq, depth=depth, pose=pose))


@pytest.fixture
def cheap_session() -> SessionState:
    spec = make_spec("geometric", strategy="random")
    return SessionState("cheap", spec, torch.device("cpu"), STRATEGIES["random"], create_occupancy(spec.planner))


def test_after_a_reset_record_the_restored_session_has_no_frames(tmp_path, cheap_session):
    journal = JournalStore(tmp_path).create("cheap", header_of(cheap_session))
    for seq in range(2):
        payload = wall_payload(cheap_session, seq)
        observe(cheap_session, payload)
        journal.observe(payload)
    outcome = plan(cheap_session)
    journal.plan(outcome.update, "r0", pack(outcome.result))
    journal.reset()
    journal.detach()
    session, last = restore(recover_one(tmp_path), build)
    assert session.n_frames == 0 and session.n_plans == 0 and len(session.map) == 0 and session.last_seq is None
    assert last is None  # reset forgets the last plan too
    assert session.rng.bit_generator.state == np.random.default_rng(cheap_session.spec.seed).bit_generator.state


def test_a_closed_session_is_deleted_and_not_recovered(tmp_path, cheap_session):
    store = JournalStore(tmp_path)
    journal = store.create("cheap", header_of(cheap_session))
    journal.observe(wall_payload(cheap_session, 0))
    journal.close()
    assert not (tmp_path / "sessions" / "cheap").exists()
    assert list((tmp_path / "sessions").iterdir()) == []
    assert store.recover() == []
    with pytest.raises(RuntimeError, match="closed or detached"):
        journal.observe(wall_payload(cheap_session, 1))


def test_a_reopened_journal_continues_where_it_stopped(tmp_path, cheap_session):
    store = JournalStore(tmp_path, snapshot_every=3)
    journal = store.create("cheap", header_of(cheap_session))
    for seq in range(4):
        payload = wall_payload(cheap_session, seq)
        observe(cheap_session, payload)
        journal.observe(payload)
        journal.maybe_snapshot(cheap_session)
    journal.detach()
    (recovered,) = store.recover()
    session, _ = restore(recovered, build)
    reopened = store.reopen(recovered, session)
    assert reopened.records_since_snapshot == len(recovered.records) == 1
    for seq in range(4, 6):
        payload = wall_payload(session, seq)
        observe(session, payload)
        observe(cheap_session, payload)
        reopened.observe(payload)
        snapped = reopened.maybe_snapshot(session)
    assert snapped  # the records before reopening counted towards the next snapshot
    reopened.detach()
    restored, _ = restore(recover_one(tmp_path), build)
    assert_same(restored.state_dict(), frozen_state(cheap_session))


def test_create_refuses_an_existing_session_and_ids_outside_the_folder(tmp_path, cheap_session):
    store = JournalStore(tmp_path)
    store.create("cheap", header_of(cheap_session)).detach()
    with pytest.raises(FileExistsError, match="already exists"):
        store.create("cheap", header_of(cheap_session))
    for bad in ("..", ".hidden", "a/b"):
        with pytest.raises(ValueError, match="session id"):
            store.create(bad, {})


# ------------------------------------------------------------------ files


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_journal_files_are_private_to_the_daemon(tmp_path, cheap_session):
    state_dir = tmp_path / "new" / "state"
    journal = JournalStore(state_dir, snapshot_every=1).create("cheap", header_of(cheap_session))
    payload = wall_payload(cheap_session, 0)
    observe(cheap_session, payload)
    journal.observe(payload)
    assert journal.maybe_snapshot(cheap_session)
    directory = state_dir / "sessions" / "cheap"
    assert mode(state_dir) == mode(state_dir / "sessions") == mode(directory) == 0o700
    names = sorted(p.name for p in directory.iterdir())
    assert names == ["header.msgpack", "journal-00000001.log", "snapshot-00000001.pt"]
    assert all(mode(directory / name) == 0o600 for name in names)
    assert b"s3cret-token" in (directory / "header.msgpack").read_bytes()


def test_a_session_with_a_garbage_header_is_moved_aside_and_the_others_recovered(tmp_path, cheap_session, caplog):
    store = JournalStore(tmp_path)
    for sid in ("bad", "good"):
        header = {**header_of(cheap_session), "session_id": sid}
        store.create(sid, header).detach()
    (tmp_path / "sessions" / "bad" / "header.msgpack").write_bytes(b"\x00garbage, not a header\xff")
    (tmp_path / "sessions" / "headless").mkdir()
    with caplog.at_level(logging.WARNING, logger="magician.service.journal"):
        recovered = store.recover()
    assert [r.session_id for r in recovered] == ["good"]
    assert "session bad cannot be recovered" in caplog.text and "session headless cannot be recovered" in caplog.text
    aside = tmp_path / "sessions" / ".broken-bad-1"
    assert (aside / "header.msgpack").read_bytes().startswith(b"\x00garbage")  # kept, never deleted
    assert (tmp_path / "sessions" / ".broken-headless-1").is_dir()
    assert [r.session_id for r in store.recover()] == ["good"]  # and skipped from then on


# ------------------------------------------------------------------ encoding, writes, fsync policy


def test_plan_updates_survive_the_record_encoding_exactly():
    rng = np.random.default_rng(12345)
    rng.integers(10, size=7)
    state = rng.bit_generator.state
    assert state["state"]["state"] >= 2**64 or state["state"]["inc"] >= 2**64  # beyond msgpack's ints
    update = PlanUpdate(rng_state=state, first_plan_gain=0.1 + 0.2,
                        sent=(np.array([0.1, -2.0, 3.5]), np.array([1e-300, 2.0, np.pi])), plans_without_gain=7)
    import msgpack

    back = decode_update(decode_value(msgpack.unpackb(msgpack.packb(encode_update(update)), raw=False)))
    assert back.rng_state == state and back.first_plan_gain == update.first_plan_gain and back.plans_without_gain == 7
    older = {k: v for k, v in encode_update(update).items() if k != "plans_without_gain"}  # a journal from before the count
    assert decode_update(decode_value(older)).plans_without_gain is None
    assert all(np.array_equal(a, b) and a.dtype == np.float64 for a, b in zip(back.sent, update.sent))
    assert decode_value(encode_value([-(2**70), 2**64 - 1, -(2**63)])) == [-(2**70), 2**64 - 1, -(2**63)]


def test_a_failed_write_leaves_no_partial_record(tmp_path, cheap_session, monkeypatch):
    journal = JournalStore(tmp_path).create("cheap", header_of(cheap_session))
    journal.observe(wall_payload(cheap_session, 0))

    def half_then_fail(fd, parts):
        os.write(fd, b"".join(parts)[:100])
        raise OSError(28, "No space left on device")

    with monkeypatch.context() as patch:
        patch.setattr(journal_module.os, "writev", half_then_fail)
        with pytest.raises(OSError, match="No space"):
            journal.observe(wall_payload(cheap_session, 1))
    journal.observe(wall_payload(cheap_session, 2))
    journal.detach()
    recovered = recover_one(tmp_path)
    assert not recovered.damaged
    assert [ObserveRequest.model_validate(unpack(r["payload"])).seq for r in recovered.records] == [0, 2]


@pytest.mark.parametrize("policy, expected_syncs", [("always", 5), ("interval", 1), ("never", 0)])
def test_the_fsync_policy_decides_how_often_records_are_synced(tmp_path, cheap_session, monkeypatch, policy,
                                                              expected_syncs):
    journal = JournalStore(tmp_path, fsync=policy, fsync_interval_s=3600).create("cheap", header_of(cheap_session))
    syncs = []
    monkeypatch.setattr(journal_module.os, "fdatasync", lambda fd: syncs.append(fd))
    for seq in range(5):
        journal.observe(wall_payload(cheap_session, seq))
    journal.detach()  # interval: the records of the last interval are synced on detach
    assert len(syncs) == expected_syncs


def test_bad_store_options_are_refused(tmp_path):
    with pytest.raises(ValueError, match="fsync policy 'sometimes'"):
        JournalStore(tmp_path, fsync="sometimes")
    with pytest.raises(ValueError, match="snapshot_every"):
        JournalStore(tmp_path, snapshot_every=0)
