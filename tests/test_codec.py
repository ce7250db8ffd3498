"""The msgpack array codec: every allowed dtype round-trips bit for bit whatever the input layout,
and anything the protocol does not allow is refused with a message saying why."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from magician.schemas import (
    ALLOWED_DTYPES,
    Beam,
    Box,
    CloseReply,
    CloseRequest,
    CodecError,
    CreateSessionReply,
    CreateSessionRequest,
    DroneGridSpace,
    ErrorBody,
    ErrorCode,
    HealthReply,
    HealthRequest,
    Intrinsics,
    ListSessionsReply,
    ListSessionsRequest,
    ObserveReply,
    ObserveRequest,
    PlanarSpace,
    PlanRequest,
    PlanResult,
    PlanStats,
    PlanStatus,
    ResetReply,
    ResetRequest,
    SessionInfo,
    SessionSpec,
    StateReply,
    StateRequest,
    decode_array,
    encode_array,
    pack,
    unpack,
)


def _sample(dtype: str, shape: tuple[int, ...]) -> np.ndarray:
    rng = np.random.default_rng(0)
    if dtype == "bool":
        return rng.random(shape) > 0.5
    if dtype.startswith("float"):
        return rng.normal(size=shape).astype(dtype)
    info = np.iinfo(dtype)
    return rng.integers(max(info.min, -1000), min(info.max, 1000), size=shape).astype(dtype)


def _round_trip(a: np.ndarray) -> np.ndarray:
    return decode_array(unpack(pack(encode_array(a))))


@pytest.mark.parametrize("dtype", ALLOWED_DTYPES)
@pytest.mark.parametrize("shape", [(), (0,), (3, 0), (7,), (4, 5), (2, 3, 4)], ids=str)
def test_every_dtype_and_shape_round_trips(dtype, shape):
    a = _sample(dtype, shape)
    b = _round_trip(a)
    assert b.dtype == a.dtype and b.shape == a.shape
    np.testing.assert_array_equal(b, a)


@pytest.mark.parametrize("dtype", ALLOWED_DTYPES)
def test_non_contiguous_input_round_trips(dtype):
    a = _sample(dtype, (6, 8))[::2, 1::3].T
    assert not a.flags.c_contiguous
    np.testing.assert_array_equal(_round_trip(a), a)


@pytest.mark.parametrize("dtype", ["uint16", "int32", "int64", "float32", "float64"])
def test_big_endian_input_travels_little_endian(dtype):
    a = _sample(dtype, (3, 4)).astype(np.dtype(dtype).newbyteorder(">"))
    encoded = encode_array(a)
    assert encoded["dtype"] == dtype
    assert encoded["data"] == a.astype(np.dtype(dtype).newbyteorder("<")).tobytes()
    b = decode_array(encoded)
    assert b.dtype.isnative
    np.testing.assert_array_equal(b, a)


def test_float_special_values_survive():
    a = np.array([np.nan, np.inf, -np.inf, -0.0, 1e-45], np.float32)
    np.testing.assert_array_equal(_round_trip(a), a)
    assert np.signbit(_round_trip(a)[3])


@pytest.mark.parametrize("delta", [-1, 1, -4])
def test_wrong_byte_count_is_refused(delta):
    enc = encode_array(np.zeros((4, 4), np.float32))
    enc["data"] = enc["data"][:delta] if delta < 0 else enc["data"] + b"\0" * delta
    with pytest.raises(CodecError, match="bytes but dtype float32"):
        decode_array(enc)


@pytest.mark.parametrize("dtype", ["complex64", "float16", "object", "<f4", "int8", ""])
def test_unknown_dtype_is_refused(dtype):
    with pytest.raises(CodecError, match="not allowed"):
        decode_array({"dtype": dtype, "shape": [1], "data": b"\0" * 8})


def test_encoding_an_unsupported_dtype_is_refused():
    with pytest.raises(CodecError, match="cannot travel"):
        encode_array(np.zeros(3, np.complex64))


@pytest.mark.parametrize("shape", [[-1], [2.0], [True], "12", None, [1] * 9, [[2]]], ids=repr)
def test_bad_shape_is_refused(shape):
    with pytest.raises(CodecError, match="shape"):
        decode_array({"dtype": "uint8", "shape": shape, "data": b"\0\0"})


@pytest.mark.parametrize("value", [
    [1, 2], b"raw", {"dtype": "uint8", "shape": [1]}, {"dtype": "uint8", "shape": [1], "data": b"\0", "x": 1},
], ids=["list", "bytes", "missing data", "extra key"])
def test_non_array_maps_are_refused(value):
    with pytest.raises(CodecError, match="exactly the keys"):
        decode_array(value)


def test_array_data_must_be_bytes():
    with pytest.raises(CodecError, match="must be bytes"):
        decode_array({"dtype": "uint8", "shape": [2], "data": "ab"})


@pytest.mark.parametrize("payload", [b"\xc1", b"\x92\x01", b"", b"\x81\x01\x02"], ids=["reserved", "truncated", "empty", "int key"])
def test_invalid_msgpack_is_a_codec_error(payload):
    with pytest.raises(CodecError, match="not valid msgpack"):
        unpack(payload)


def test_non_map_payload_is_not_a_request():
    with pytest.raises(Exception, match="valid dictionary|dict"):
        HealthRequest.model_validate(unpack(msgpack.packb([1, 2, 3])))


def test_pickle_is_never_used_for_unknown_objects():
    with pytest.raises(TypeError, match="cannot encode"):
        pack({"x": object()})


# ---------------------------------------------------------------- every model on the wire

BOX = Box(min=(-1.0, -2.0, 0.0), max=(3.0, 4.0, 5.0))
INTR = Intrinsics.from_vertical_fov(8, 6)
SPEC = SessionSpec(bounds=BOX, action_space=DroneGridSpace(camera_box=BOX, nx=2, ny=3, nz=1), sensor_intrinsics=INTR, seed=5)
PLANAR_SPEC = SessionSpec(bounds=BOX, action_space=PlanarSpace(area=BOX), label="wheels")
POSE = DroneGridSpace(camera_box=BOX, nx=2, ny=3, nz=1).pose((1, 2, 0, 3, 7))
POSES = np.stack([POSE, POSE])
DEPTH = np.linspace(0, 9, 48, dtype=np.float32).reshape(6, 8)

MODELS = [
    HealthRequest(),
    HealthReply(planner="p", version="1", device="cpu", n_sessions=2, uptime_s=1.5, strategies=["random"]),
    CreateSessionRequest(spec=SPEC, session_id="abc"),
    CreateSessionRequest(spec=PLANAR_SPEC),
    CreateSessionReply(session_id="abc", spec=SPEC, token="t" * 32),
    ListSessionsRequest(),
    ListSessionsReply(sessions=[SessionInfo(session_id="a", strategy="random", label="", n_frames=1, n_plans=0, created_at=1.0)]),
    ObserveRequest(seq=3, depth=DEPTH, pose=POSE, intrinsics=INTR, timestamp=2.5),
    ObserveRequest(seq=4, depth=(DEPTH * 1000).astype(np.uint16), pose=POSE, depth_scale=0.001),
    ObserveReply(seq=3, integrated=True, n_valid_pixels=47, n_points_added=40, n_map_points=40, n_frames=1),
    PlanRequest(horizon=3, return_beams=True),
    PlanResult(
        status=PlanStatus.OK, reason="", strategy="random", poses=POSES, actions=["x+", "y-"], gains=[0.0, 1.5],
        execute_steps=1, plan_index=0, stats=PlanStats(time_s=0.1, stage_times_s={"search": 0.1}),
        beams=[Beam(poses=POSES, actions=["x+", "y-"], gain=1.5)],
    ),
    StateRequest(include_points=True, max_points=10),
    StateReply(session_id="a", spec=SPEC, n_frames=1, n_plans=0, last_seq=3, n_map_points=2,
               current_pose=POSE, map_points=np.zeros((2, 3), np.float32)),
    ResetRequest(),
    ResetReply(session_id="a"),
    CloseRequest(),
    CloseReply(session_id="a", n_frames=1),
    ErrorBody(code=ErrorCode.NOT_FOUND, message="gone", details={"session_id": "a"}),
]


def _assert_same(a, b):
    if isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)
    elif isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            _assert_same(a[k], b[k])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            _assert_same(x, y)
    else:
        assert a == b


@pytest.mark.parametrize("model", MODELS, ids=lambda m: type(m).__name__)
def test_every_model_round_trips_through_msgpack(model):
    again = type(model).model_validate(unpack(pack(model)))
    _assert_same(model.model_dump(), again.model_dump())
