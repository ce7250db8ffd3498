"""Malformed requests sent raw over Zenoh (no client-side validation in the way): each gets the exact
error code and a message that says what was wrong, and the daemon and a good session survive it.

The last tests drive the :class:`Dispatcher` in-process for limits that are slow to reach over the
wire (session count) and for the ``internal`` path.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import msgpack
import numpy as np
import pytest

from magician.schemas import (
    ENCODING,
    MAX_DEPTH_PIXELS,
    PROTOCOL_VERSION,
    CreateSessionRequest,
    ErrorCode,
    ObserveRequest,
    PlanRequest,
    pack,
    procedure_key,
    session_key,
    unpack,
)
from magician.service.dispatch import Dispatcher
from magician.service.strategies import STRATEGIES

H, W = 48, 64  # the small specs' sensor resolution


def raw_call(zenoh_session, key: str, payload: bytes | None, timeout: float = 10.0) -> tuple[bool, dict]:
    """One raw query: (ok, decoded body)."""
    for reply in zenoh_session.get(key, payload=payload, encoding=ENCODING, timeout=timeout):
        if reply.ok is not None:
            return True, unpack(reply.ok.payload.to_bytes())
        return False, unpack(reply.err.payload.to_bytes())
    raise AssertionError(f"no reply at all on {key}")


def array(a: np.ndarray) -> dict[str, Any]:
    """An array as the wire carries it, built by hand."""
    a = np.ascontiguousarray(a)
    return {"dtype": a.dtype.name, "shape": list(a.shape), "data": a.astype(a.dtype.newbyteorder("<")).tobytes()}


def level_pose() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]  # looking along +X, camera +Y down
    T[:3, 3] = [0.0, 0.0, 10.0]
    return T


def observe_body(depth: Any = None, pose: Any = None, **extra: Any) -> dict[str, Any]:
    body = {
        "protocol_version": PROTOCOL_VERSION,
        "seq": 1000,
        "depth": array(np.full((H, W), 5.0, np.float32)) if depth is None else depth,
        "pose": array(level_pose()) if pose is None else pose,
    }
    body.update(extra)
    return body


def scaled_pose() -> np.ndarray:
    T = level_pose()
    T[:3, :3] *= 2.0
    return T


def mirrored_pose() -> np.ndarray:
    T = level_pose()
    T[:3, 0] *= -1.0
    return T


def nan_pose() -> np.ndarray:
    T = level_pose()
    T[0, 3] = np.nan
    return T


@dataclass
class Case:
    name: str
    procedure: str
    payload: Callable[[dict], bytes | None]  # ctx -> raw payload
    code: ErrorCode
    says: str  # a fragment the message must contain
    on_session: bool = True  # session key (the good session) or planner key


def pk(body: Any) -> bytes:
    return msgpack.packb(body, use_bin_type=True)


CASES = [
    Case("depth shape vs sensor intrinsics", "observe",
         lambda ctx: pk(observe_body(depth=array(np.full((H - 8, W), 5.0, np.float32)))),
         ErrorCode.INVALID_ARGUMENT, "does not match intrinsics"),
    Case("depth shape vs request intrinsics", "observe",
         lambda ctx: pk(observe_body(intrinsics=dict(fx=20.0, fy=20.0, cx=16.0, cy=12.0, width=32, height=24))),
         ErrorCode.INVALID_ARGUMENT, "does not match intrinsics"),
    Case("float64 depth", "observe",
         lambda ctx: pk(observe_body(depth=array(np.full((H, W), 5.0, np.float64)))),
         ErrorCode.INVALID_ARGUMENT, "depth dtype must be float32"),
    Case("int32 depth", "observe",
         lambda ctx: pk(observe_body(depth=array(np.full((H, W), 5, np.int32)))),
         ErrorCode.INVALID_ARGUMENT, "depth dtype must be float32"),
    Case("uint16 depth without scale", "observe",
         lambda ctx: pk(observe_body(depth=array(np.full((H, W), 5000, np.uint16)))),
         ErrorCode.INVALID_ARGUMENT, "depth_scale"),
    Case("negative depth", "observe",
         lambda ctx: pk(observe_body(depth=array(np.full((H, W), -1.0, np.float32)))),
         ErrorCode.INVALID_ARGUMENT, "negative"),
    Case("-inf depth", "observe",
         lambda ctx: pk(observe_body(depth=array(np.full((H, W), -np.inf, np.float32)))),
         ErrorCode.INVALID_ARGUMENT, "negative"),
    Case("oversized depth image", "observe",
         lambda ctx: pk(observe_body(depth=array(np.zeros((MAX_DEPTH_PIXELS // 4096 + 1, 4096), np.uint16)), depth_scale=0.001)),
         ErrorCode.RESOURCE_EXHAUSTED, "exceeds the limit"),
    Case("NaN in pose", "observe", lambda ctx: pk(observe_body(pose=array(nan_pose()))),
         ErrorCode.INVALID_ARGUMENT, "NaN"),
    Case("scaled (non-rigid) pose", "observe", lambda ctx: pk(observe_body(pose=array(scaled_pose()))),
         ErrorCode.INVALID_ARGUMENT, "orthonormal"),
    Case("mirrored pose (det -1)", "observe", lambda ctx: pk(observe_body(pose=array(mirrored_pose()))),
         ErrorCode.INVALID_ARGUMENT, "det +1"),
    Case("array byte count mismatch", "observe",
         lambda ctx: pk(observe_body(depth={"dtype": "float32", "shape": [H, W], "data": b"\0" * (H * W * 4 - 4)})),
         ErrorCode.INVALID_ARGUMENT, "bytes but dtype float32"),
    Case("unknown array dtype", "observe",
         lambda ctx: pk(observe_body(depth={"dtype": "complex64", "shape": [H, W], "data": b"\0" * (H * W * 8)})),
         ErrorCode.INVALID_ARGUMENT, "not allowed"),
    Case("missing fields", "observe", lambda ctx: pk({"protocol_version": PROTOCOL_VERSION, "seq": 1}),
         ErrorCode.INVALID_ARGUMENT, "pose: Field required"),  # depth or points: one of two, neither required
    Case("unknown field", "observe", lambda ctx: pk(observe_body(colour="red")),
         ErrorCode.INVALID_ARGUMENT, "colour: Extra inputs are not permitted"),
    Case("garbage bytes", "observe", lambda ctx: b"\xc1\xc1 not msgpack",
         ErrorCode.INVALID_ARGUMENT, "not valid msgpack"),
    Case("payload not a map", "observe", lambda ctx: pk([1, 2, 3]),
         ErrorCode.INVALID_ARGUMENT, "must be a msgpack map"),
    Case("protocol version mismatch", "observe", lambda ctx: pk(observe_body(protocol_version=PROTOCOL_VERSION + 1)),
         ErrorCode.FAILED_PRECONDITION, "protocol_version"),
    Case("execute_steps beyond horizon", "plan",
         lambda ctx: pk({"protocol_version": PROTOCOL_VERSION, "horizon": 2, "execute_steps": 3}),
         ErrorCode.INVALID_ARGUMENT, "cannot exceed horizon"),
    Case("discount out of range", "plan",
         lambda ctx: pk({"protocol_version": PROTOCOL_VERSION, "discount": 1.5}),
         ErrorCode.INVALID_ARGUMENT, "discount: Input should be less than or equal to 1"),
    Case("unknown session procedure", "fly", lambda ctx: pk({}),
         ErrorCode.UNIMPLEMENTED, "unknown session procedure 'fly'"),
    Case("planner procedure on a session key", "health", lambda ctx: pk({}),
         ErrorCode.UNIMPLEMENTED, "not a session procedure"),
    Case("unknown planner procedure", "fly", lambda ctx: pk({}),
         ErrorCode.UNIMPLEMENTED, "unknown planner procedure 'fly'", on_session=False),
    Case("session procedure on the planner key", "observe", lambda ctx: pk(observe_body()),
         ErrorCode.UNIMPLEMENTED, "sessions/<id>", on_session=False),
    Case("unknown strategy", "create_session",
         lambda ctx: pk({"protocol_version": PROTOCOL_VERSION, "spec": {**ctx["spec"], "strategy": "teleport"}}),
         ErrorCode.UNIMPLEMENTED, "unknown strategy 'teleport'", on_session=False),
    Case("invalid session id", "create_session",
         lambda ctx: pk({"protocol_version": PROTOCOL_VERSION, "spec": ctx["spec"], "session_id": "a b"}),
         ErrorCode.INVALID_ARGUMENT, "session id", on_session=False),
    Case("session id already in use", "create_session",
         lambda ctx: pk({"protocol_version": PROTOCOL_VERSION, "spec": ctx["spec"], "session_id": ctx["session_id"]}),
         ErrorCode.FAILED_PRECONDITION, "already in use", on_session=False),
    Case("bounds with max below min", "create_session",
         lambda ctx: pk({"protocol_version": PROTOCOL_VERSION,
                         "spec": {**ctx["spec"], "bounds": {"min": [0, 0, 0], "max": [1, -1, 1]}}}),
         ErrorCode.INVALID_ARGUMENT, "spec.bounds", on_session=False),
]


@pytest.fixture(scope="module")
def good_session(client, small_spec, frame):
    spec = small_spec()
    with client.create_session(spec) as session:
        session.observe(*frame(spec))
        yield session


def _context(good_session) -> dict:
    return {"session_id": good_session.id, "spec": good_session.spec.model_dump(mode="python")}


def with_token(payload: bytes | None, token: str) -> bytes | None:
    """``payload`` with the session's token added when it is a map: the cases test what comes after
    the token check (those that fail before it, garbage bytes or a wrong version, are unaffected)."""
    try:
        body = unpack(payload) if payload else None
    except Exception:
        return payload
    return pk({**body, "token": token}) if isinstance(body, dict) else payload


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_bad_request_gets_its_error_code_and_harms_nothing(case, client, good_session):
    planner = client.planner
    key = session_key(planner, good_session.id, case.procedure) if case.on_session else procedure_key(planner, case.procedure)
    frames_before = good_session.state().n_frames

    payload = case.payload(_context(good_session))
    ok, body = raw_call(client.zenoh_session, key, with_token(payload, good_session.token) if case.on_session else payload)

    assert not ok, body
    assert body["code"] == case.code.value, body
    assert case.says in body["message"], body["message"]
    assert client.health().status == "ok"
    assert good_session.state().n_frames == frames_before


def test_unknown_session_is_not_found(client):
    ok, body = raw_call(client.zenoh_session, session_key(client.planner, "ghost", "state"), pk({}))
    assert not ok and body["code"] == "not_found"
    assert "ghost" in body["message"] and body["details"]["session_id"] == "ghost"
    assert body["details"]["boot_id"] == client.health().boot_id and "restarted" in body["message"]


def test_version_mismatch_details_give_expected_and_got(client, good_session):
    ok, body = raw_call(client.zenoh_session, session_key(client.planner, good_session.id, "state"),
                        pk({"protocol_version": 99}))
    assert not ok and body["code"] == "failed_precondition"
    assert body["details"] == {"expected": PROTOCOL_VERSION, "got": 99}


def test_validation_errors_are_listed_in_details(client, good_session):
    ok, body = raw_call(client.zenoh_session, session_key(client.planner, good_session.id, "observe"),
                        pk({"protocol_version": PROTOCOL_VERSION, "token": good_session.token}))
    assert not ok
    assert {e["loc"] for e in body["details"]["errors"]} == {"seq", "pose"}


def test_empty_payload_means_all_defaults(client):
    ok, body = raw_call(client.zenoh_session, procedure_key(client.planner, "health"), None)
    assert ok and body["status"] == "ok"


# ---------------------------------------------------------------- in-process dispatcher


def _ok(dispatcher: Dispatcher, key: str, request) -> dict:
    ok, raw = dispatcher.handle(key, pack(request))
    assert ok, unpack(raw)
    return unpack(raw)


def test_too_many_sessions_is_resource_exhausted(small_spec):
    dispatcher = Dispatcher("inproc", "cpu", max_sessions=2)
    create = procedure_key("inproc", "create_session")
    for _ in range(2):
        _ok(dispatcher, create, CreateSessionRequest(spec=small_spec()))
    ok, raw = dispatcher.handle(create, pack(CreateSessionRequest(spec=small_spec())))
    assert not ok and unpack(raw)["code"] == "resource_exhausted"
    assert "close one first" in unpack(raw)["message"]


def test_key_of_another_planner_is_invalid_argument():
    ok, raw = Dispatcher("inproc", "cpu").handle(procedure_key("other", "health"), None)
    assert not ok and unpack(raw)["code"] == "invalid_argument"


def test_failing_strategy_is_internal_and_leaves_the_session_as_it_was(small_spec, frame):
    random_walk = STRATEGIES["random"]
    failing = [True]

    def flaky(view, params, return_beams):
        outcome = random_walk(view, params, return_beams)  # draws random numbers, then fails
        if failing[0]:
            raise RuntimeError("strategy bug")
        return outcome

    spec = small_spec()
    dispatcher = Dispatcher("inproc", "cpu", strategies={**STRATEGIES, "random": flaky})
    created = _ok(dispatcher, procedure_key("inproc", "create_session"), CreateSessionRequest(spec=spec))
    sid, token = created["session_id"], created["token"]
    depth, pose = frame(spec)
    _ok(dispatcher, session_key("inproc", sid, "observe"), ObserveRequest(token=token, seq=0, depth=depth, pose=pose))
    plan_key = session_key("inproc", sid, "plan")
    ok, raw = dispatcher.handle(plan_key, pack(PlanRequest(token=token)))
    assert not ok and unpack(raw)["code"] == "internal" and "strategy bug" in unpack(raw)["message"]
    failing[0] = False

    plan = _ok(dispatcher, plan_key, PlanRequest(token=token))
    assert plan["plan_index"] == 0  # the failed plan was not counted

    fresh = _ok(dispatcher, procedure_key("inproc", "create_session"), CreateSessionRequest(spec=spec))
    _ok(dispatcher, session_key("inproc", fresh["session_id"], "observe"),
        ObserveRequest(token=fresh["token"], seq=0, depth=depth, pose=pose))
    again = _ok(dispatcher, session_key("inproc", fresh["session_id"], "plan"), PlanRequest(token=fresh["token"]))
    assert again["actions"] == plan["actions"]
