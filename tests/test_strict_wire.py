"""Strict wire types as specifications: what msgpack delivers is validated as it is, without coercion
(no "7" for 7, no 1 for true, no float32 pose widened), every float field refuses NaN and infinity
in words that say so, absurd magnitudes and oversized action spaces are refused when the session
spec is validated, and the published JSON Schema is generated from the models and up to date.

Bodies go through msgpack (``unpack(pack(...))``) before validation, so each case sees exactly what
the daemon sees; the error is the body the daemon would reply (``validation_error_body``).
"""

from __future__ import annotations

import json
import math
import types
import typing
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import torch
from pydantic import BaseModel, ValidationError

from magician.schemas import (
    PROCEDURES,
    Box,
    DroneGridSpace,
    ErrorCode,
    Intrinsics,
    MoveReport,
    ObserveRequest,
    PlanarSpace,
    PlannerOptions,
    PlanParams,
    PlanRequest,
    PlanResult,
    PlanStats,
    PlanStatus,
    SessionSpec,
    StateRequest,
    encode_array,
    pack,
    unpack,
    validation_error_body,
)
from magician.schemas.action_space import MAX_ACTION_STATES
from magician.schemas.geometry import MAX_COORDINATE
from magician.schemas.json_schema import REGENERATE, procedure_schemas, schema_files, stale_schema_files

SCHEMA_DIR = Path(__file__).resolve().parents[1] / "docs" / "schema"

BOX = {"min": [-10, -10, 0], "max": [10, 10, 20]}
GRID = {"kind": "drone_grid", "camera_box": BOX, "nx": 5, "ny": 5, "nz": 3}
PLANAR = {"kind": "planar", "area": BOX, "camera_height": 1.5, "step": 1.0, "turn_deg": 45.0}
INTRINSICS = {"fx": 40.0, "fy": 40.0, "cx": 32.0, "cy": 24.0, "width": 64, "height": 48}


def spec_body(**changes: Any) -> dict[str, Any]:
    return {"bounds": BOX, "action_space": GRID, "sensor_intrinsics": INTRINSICS, **changes}


def observe_body(**changes: Any) -> dict[str, Any]:
    return {"seq": 3, "depth": np.full((48, 64), 5.0, np.float32), "pose": np.eye(4), **changes}


def wire(body: Any) -> Any:
    """``body`` as the receiver gets it: through msgpack."""
    return unpack(pack(body))


def refusal(model: type[BaseModel], body: dict[str, Any]) -> tuple[str, str]:
    """(code, message) of the error reply for ``body`` sent as a ``model``; fails if it validates."""
    with pytest.raises(ValidationError) as caught:
        model.model_validate(wire(body))
    error = validation_error_body(caught.value, f"{model.__name__} request")
    return error.code.value, error.message


# ---------------------------------------------------------------- no coercion

COERCIONS = [
    ("str for int", ObserveRequest, observe_body(seq="7"), "seq: Input should be a valid integer (got str '7')"),
    ("float for int", ObserveRequest, observe_body(seq=7.0), "seq: Input should be a valid integer (got float 7.0)"),
    ("bool for int", ObserveRequest, observe_body(seq=True), "seq: Input should be a valid integer (got bool True)"),
    ("str for bool", PlanRequest, {"return_beams": "yes"}, "return_beams: Input should be a valid boolean (got str 'yes')"),
    ("int for bool", StateRequest, {"include_points": 1}, "include_points: Input should be a valid boolean (got int 1)"),
    ("str for float", PlanRequest, {"discount": "0.5"}, "discount: Input should be a valid number (got str '0.5')"),
    ("bool for float", PlanRequest, {"discount": True}, "discount: Input should be a valid number (got bool True)"),
    ("float for int override", PlanRequest, {"horizon": 5.0}, "horizon: Input should be a valid integer"),
    ("bytes for str", SessionSpec, spec_body(label=b"castle"), "label: Input should be a valid string (got 6 bytes)"),
    ("float for int in a nested model", SessionSpec, spec_body(sensor_intrinsics={**INTRINSICS, "width": 64.0}),
     "sensor_intrinsics.width: Input should be a valid integer"),
    ("str in a box corner", SessionSpec, spec_body(bounds={"min": ["-10", -10, 0], "max": [10, 10, 20]}),
     "bounds.min.0: Input should be a valid number"),
    ("str for a grid size", SessionSpec, spec_body(action_space={**GRID, "nx": "5"}),
     "action_space.drone_grid.nx: Input should be a valid integer"),
    ("str for a planar step", SessionSpec, spec_body(action_space={**PLANAR, "step": "1"}),
     "action_space.planar.step: Input should be a valid number"),
    ("str for a move fraction", ObserveRequest,
     observe_body(last_move={"outcome": "refused", "travelled": "0.5"}), "last_move.travelled: Input should be a valid number"),
    ("map for a box", SessionSpec, spec_body(bounds="everything"), "bounds: Input should be"),
    ("float32 pose", ObserveRequest, observe_body(pose=np.eye(4, dtype=np.float32)), "pose dtype must be float64, got float32"),
    ("int64 pose array", ObserveRequest, observe_body(pose=np.eye(4, dtype=np.int64)), "pose dtype must be float64, got int64"),
    ("strings in a pose", ObserveRequest, observe_body(pose=[["1", "0", "0", "0"]] * 4), "nested lists must hold numbers only"),
    ("booleans in a pose", ObserveRequest, observe_body(pose=[[True, False, False, False]] * 4), "numbers only"),
]


@pytest.mark.parametrize("model, body, says", [c[1:] for c in COERCIONS], ids=[c[0] for c in COERCIONS])
def test_a_value_of_the_wrong_type_is_refused_not_coerced(model, body, says):
    code, message = refusal(model, body)
    assert code == ErrorCode.INVALID_ARGUMENT.value
    assert says in message, message


def test_a_float32_pose_on_the_wire_is_refused_not_widened():
    body = observe_body(pose=encode_array(np.eye(4, dtype=np.float32)))
    code, message = refusal(ObserveRequest, body)
    assert code == "invalid_argument" and "pose dtype must be float64, got float32" in message


def test_an_int_is_a_float():
    """msgpack and JSON writers send 1 for 1.0: float fields take ints, as numbers."""
    params = PlanParams.model_validate(wire({"discount": 1, "explored_fraction": 0}))
    assert params.discount == 1.0 and isinstance(params.discount, float)
    spec = SessionSpec.model_validate(wire(spec_body(sensor_range=40)))
    assert spec.bounds.min == (-10.0, -10.0, 0.0) and all(isinstance(v, float) for v in spec.bounds.min)


def test_what_msgpack_has_no_type_for_arrives_in_msgpack_form_and_is_accepted():
    """Lists for tuples (Box corners), value strings for enums (PlanStatus), maps for models."""
    spec = SessionSpec.model_validate(wire(spec_body(action_space=PLANAR)))
    assert isinstance(spec.bounds, Box) and isinstance(spec.action_space, PlanarSpace)
    reply = PlanResult(status=PlanStatus.EXPLORED, reason="done", strategy="frontier", poses=np.zeros((0, 4, 4)),
                       actions=[], gains=[], execute_steps=0, plan_index=0, stats=PlanStats(time_s=0.1))
    again = PlanResult.model_validate(wire(reply))
    assert again.status is PlanStatus.EXPLORED and again.poses.dtype == np.float64
    with pytest.raises(ValidationError, match="Input should be 'ok'"):
        PlanResult.model_validate({**wire(reply), "status": "finished"})


def test_a_pose_as_nested_lists_of_numbers_is_float64():
    request = ObserveRequest.model_validate(wire(observe_body(pose=np.eye(4, dtype=np.int64).tolist())))
    assert request.pose.dtype == np.float64


def test_python_side_construction_takes_numpy_floats_but_not_numpy_ints():
    """numpy float scalars are floats (float64 is a float subclass); numpy integers are not ints:
    msgpack never delivers one, and a caller converts with int()."""
    box = Box(min=tuple(np.array([0.0, 0.0, 0.0])), max=np.array([1.0, 2.0, 3.0], np.float32))
    assert box.max == (1.0, 2.0, 3.0)
    assert PlanParams(discount=np.float64(0.5)).discount == 0.5
    with pytest.raises(ValidationError, match="valid integer"):
        PlanParams(horizon=np.int64(4))
    assert PlanParams(horizon=int(np.int64(4))).horizon == 4


# ---------------------------------------------------------------- NaN and infinity

def _float_fields(model: type[BaseModel]) -> list[str]:
    """Names of the fields of ``model`` that hold one float (``float`` or ``Optional[float]``)."""
    out = []
    for name, info in model.model_fields.items():
        annotation = info.annotation
        args = typing.get_args(annotation) if typing.get_origin(annotation) in (typing.Union, types.UnionType) else ()
        if annotation is float or (float in args and len(args) == 2 and type(None) in args):
            out.append(name)
    return out


BASES: dict[type[BaseModel], dict[str, Any]] = {
    PlanParams: {},
    PlanRequest: {},
    PlannerOptions: {},
    SessionSpec: spec_body(),
    Intrinsics: INTRINSICS,
    DroneGridSpace: GRID,
    PlanarSpace: PLANAR,
    MoveReport: {"outcome": "refused"},
    ObserveRequest: observe_body(),
}
FLOAT_CASES = [(model, field, value) for model in BASES for field in _float_fields(model)
               for value in (math.nan, math.inf, -math.inf)]


def test_the_float_fields_are_found():
    found = {(model.__name__, field) for model, field, _ in FLOAT_CASES}
    assert {("PlanParams", "discount"), ("SessionSpec", "sensor_range"), ("Intrinsics", "fx"),
            ("PlanarSpace", "step"), ("MoveReport", "travelled"), ("ObserveRequest", "depth_scale")} <= found


@pytest.mark.parametrize("model, field, value", FLOAT_CASES,
                         ids=[f"{m.__name__}.{f}={v}" for m, f, v in FLOAT_CASES])
def test_nan_and_infinity_are_not_a_finite_number(model, field, value):
    code, message = refusal(model, {**BASES[model], field: value})
    assert code == "invalid_argument"
    assert f"{field}: Input should be a finite number (got float {value!r})" in message, message


def test_nan_in_a_box_corner_is_not_a_finite_number():
    code, message = refusal(SessionSpec, spec_body(bounds={"min": [0, 0, math.nan], "max": [1, 1, 1]}))
    assert "bounds.min.2: Input should be a finite number" in message


# ---------------------------------------------------------------- absurd magnitudes and sizes

ABSURD = [
    ("planar step of 1e300", spec_body(action_space={**PLANAR, "step": 1e300}), "action_space.planar.step"),
    ("planar step longer than the area", spec_body(action_space={**PLANAR, "step": 100.0}),
     "longer than the diagonal of the area"),
    ("camera box at 1e300", spec_body(action_space={**GRID, "camera_box": {"min": [0, 0, 0], "max": [1e300, 1, 1]}}),
     f"Input should be less than or equal to {MAX_COORDINATE:g}"),
    ("camera height of 1e300", spec_body(action_space={**PLANAR, "camera_height": 1e300}), "camera_height"),
    ("bounds at -1e300", spec_body(bounds={"min": [-1e300, 0, 0], "max": [1, 1, 1]}), "bounds.min.0"),
    ("cameras beyond sensor range", spec_body(sensor_range=5.0, action_space={
        **GRID, "camera_box": {"min": [50, 50, 0], "max": [60, 60, 20]}}), "beyond sensor_range (5 m)"),
    ("focal length of 1e300", spec_body(sensor_intrinsics={**INTRINSICS, "fx": 1e300}), "sensor_intrinsics.fx"),
]


@pytest.mark.parametrize("body, says", [c[1:] for c in ABSURD], ids=[c[0] for c in ABSURD])
def test_an_absurd_magnitude_is_refused_at_spec_validation(body, says):
    code, message = refusal(SessionSpec, body)
    assert code == "invalid_argument" and says in message, message


def test_a_pose_translation_of_1e300_is_refused_at_observe_validation():
    """It used to pass validation and reach the carving as an IndexError ('internal')."""
    T = np.eye(4)
    T[:3, 3] = [1e300, 0.0, 0.0]
    code, message = refusal(ObserveRequest, observe_body(pose=T))
    assert code == "invalid_argument" and "beyond +-100000 m (MAX_COORDINATE)" in message


def test_a_huge_drone_grid_is_refused_with_its_state_count_and_the_limit():
    code, message = refusal(SessionSpec, spec_body(action_space={**GRID, "nx": 1000, "ny": 1000, "nz": 1000}))
    assert code == "invalid_argument"
    assert "50,000,000,000 states (1000 x 1000 x 1000 positions x 50 orientations)" in message
    assert f"the limit of {MAX_ACTION_STATES:,}" in message


def test_a_planar_space_of_tiny_steps_is_refused_with_its_state_count():
    code, message = refusal(SessionSpec, spec_body(action_space={**PLANAR, "step": 0.001}))
    assert code == "invalid_argument"
    assert "positions 0.001 m apart x 8 headings" in message and f"{MAX_ACTION_STATES:,}" in message


def test_the_largest_allowed_grid_is_accepted():
    n = round(MAX_ACTION_STATES ** (1 / 3))  # 100 x 100 x 100 positions, one orientation
    space = {**GRID, "nx": n, "ny": n, "nz": n, "n_elevation": 1, "n_azimuth": 1}
    assert SessionSpec.model_validate(wire(spec_body(action_space=space))).action_space.n_states == MAX_ACTION_STATES


# ---------------------------------------------------------------- frontier: status and reason agree

def _frontier_session():
    from magician.service.session_state import SessionState
    from magician.service.strategies import STRATEGIES

    spec = SessionSpec.model_validate(wire(spec_body(strategy="frontier")))
    state = SessionState("frontier", spec, torch.device("cpu"), STRATEGIES["frontier"])
    depth = np.full((48, 64), 5.0, np.float32)  # a wall 5 m ahead of the centre of the grid
    state.integrate(ObserveRequest(seq=0, depth=depth, pose=spec.action_space.pose((2, 2, 1, 2, 0))))
    return state


def test_frontier_explored_with_frontier_left_says_none_is_reachable(monkeypatch):
    from magician.service import frontier

    monkeypatch.setattr(frontier, "count_in_view", lambda points, poses, *a: np.zeros(len(poses), np.int64))
    state = _frontier_session()
    plan = state.plan(state.spec.params)
    n = plan.stats.n_candidates
    assert plan.status is PlanStatus.EXPLORED and n > 0
    assert plan.reason.startswith(f"explored: {n} frontier points remain, but no pose the robot can reach"), plan.reason
    assert f"(all {state.spec.action_space.n_states:,} searched)" in plan.reason
    assert plan.reason.endswith("the rest of the frontier is out of reach")


def test_frontier_explored_when_the_search_budget_ran_out_says_so(monkeypatch):
    from magician.service import frontier

    monkeypatch.setattr(frontier, "count_in_view", lambda points, poses, *a: np.zeros(len(poses), np.int64))
    monkeypatch.setattr(frontier, "MAX_BFS_STATES", 12)
    state = _frontier_session()
    plan = state.plan(state.spec.params)
    assert plan.status is PlanStatus.EXPLORED
    assert plan.reason.startswith("explored as far as the search reaches"), plan.reason
    assert "(the search budget, MAX_BFS_STATES)" in plan.reason
    assert plan.reason.endswith("poses farther away were not searched")


# ---------------------------------------------------------------- JSON Schema

def test_the_schema_covers_every_procedure_with_request_reply_and_error():
    schemas = procedure_schemas()
    assert list(schemas) == list(PROCEDURES)
    for name, (request, reply) in PROCEDURES.items():
        entry = schemas[name]
        assert entry["request"]["title"] == request.__name__ and entry["reply"]["title"] == reply.__name__
        assert set(entry["request"]["properties"]) == set(request.model_fields)
        assert entry["error"]["properties"]["code"]["$ref"] == "#/$defs/ErrorCode"
        assert entry["key"].endswith(f"/{name}")


def test_the_schema_carries_limits_discriminator_tags_and_the_array_map():
    create = procedure_schemas()["create_session"]["request"]
    defs = create["$defs"]
    assert defs["SessionSpec"]["properties"]["action_space"]["discriminator"] == {
        "propertyName": "kind", "mapping": {"drone_grid": "#/$defs/DroneGridSpace", "planar": "#/$defs/PlanarSpace"}}
    discount = defs["PlanParams"]["properties"]["discount"]  # a number in (0, 1], or null: the robot's
    number = next(branch for branch in discount["anyOf"] if branch.get("type") == "number")
    assert number["exclusiveMinimum"] == 0 and number["maximum"] == 1
    assert {"type": "null"} in discount["anyOf"]
    assert defs["DroneGridSpace"]["properties"]["nx"] == {"maximum": 1000, "minimum": 1, "title": "Nx", "type": "integer"}
    observe = procedure_schemas()["observe"]["request"]
    for image_or_cloud in ("depth", "points"):  # exactly one of them, so each may be null
        assert observe["properties"][image_or_cloud]["anyOf"] == [{"$ref": "#/$defs/EncodedArray"}, {"type": "null"}]
    assert observe["$defs"]["EncodedArray"]["required"] == ["dtype", "shape", "data"]
    pose = observe["properties"]["pose"]["anyOf"][0]["properties"]
    assert pose["dtype"] == {"type": "string", "const": "float64"} and pose["shape"]["const"] == [4, 4]


def test_the_schema_is_deterministic_and_msgpack_and_json_safe():
    first, second = procedure_schemas(), procedure_schemas()
    assert first == second and schema_files() == schema_files()
    assert msgpack.unpackb(msgpack.packb(first, use_bin_type=True), raw=False) == first
    assert json.loads(json.dumps(first, allow_nan=False)) == first


def test_the_committed_schema_files_are_up_to_date():
    stale = stale_schema_files(SCHEMA_DIR)
    assert not stale, f"docs/schema is out of date ({', '.join(stale)}): regenerate with `{REGENERATE}`"


@pytest.mark.parametrize("field", ["sensor_range", "collision_radius"])
def test_absurd_ranges_are_refused_at_validation(field):
    from magician.schemas import Box, DroneGridSpace, SessionSpec
    from magician.schemas.messages import validation_error_body

    box = Box(min=(0.0, 0.0, 0.0), max=(10.0, 10.0, 10.0))
    extra = {"sensor_range": 1e300} if field == "sensor_range" else {"planner": {"collision_radius": 1e300}}
    with pytest.raises(ValidationError) as refused:
        SessionSpec(bounds=box, action_space=DroneGridSpace(camera_box=box, nx=3, ny=3, nz=3), **extra)
    body = validation_error_body(refused.value, "create_session request")
    assert body.code.value == "invalid_argument" and field in body.message and "less than or equal" in body.message
