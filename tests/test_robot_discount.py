"""The discount a session gets when its spec gives none depends on its robot (issue 12 §3): 1.0 for a
planar robot, whose 30-degree turns made views a few steps away weigh too little under 0.7, and 0.7
on a drone grid, where 1.0 let replanning postpone the best view."""

from __future__ import annotations

import pytest

from magician.schemas import (
    MODEL_DISCOUNT,
    ROBOT_DISCOUNT,
    Box,
    DroneGridSpace,
    PlanarSpace,
    PlannerOptions,
    PlanParams,
    PlanRequest,
    SessionSpec,
    default_discount,
)

BOUNDS = Box(min=(-5, -5, 0), max=(5, 5, 3))
PLANAR = PlanarSpace(area=Box(min=(-4, -4, 0), max=(4, 4, 2)), camera_height=1.2)
DRONE = DroneGridSpace(camera_box=Box(min=(-4, -4, 1), max=(4, 4, 2)), nx=4, ny=4, nz=2)


@pytest.mark.parametrize("space, expected", [(PLANAR, 1.0), (DRONE, 0.7)])
def test_a_session_without_a_discount_gets_its_robots(space, expected):
    assert ROBOT_DISCOUNT[space.kind] == expected
    spec = SessionSpec(bounds=BOUNDS, action_space=space)
    assert spec.params.discount == expected
    # Resolved once, in the spec: what travels (and is journaled) says it.
    again = SessionSpec.model_validate(spec.model_dump())
    assert again.params.discount == expected
    wire = SessionSpec.model_validate({**spec.model_dump(), "params": {"horizon": 4}})
    assert wire.params.discount == expected and wire.params.horizon == 4


@pytest.mark.parametrize("space", [PLANAR, DRONE])
def test_a_discount_the_client_gives_is_kept(space):
    spec = SessionSpec(bounds=BOUNDS, action_space=space, params=PlanParams(discount=0.85))
    assert spec.params.discount == 0.85
    # A plan call that does not override it keeps the session's; one that does, overrides it.
    assert spec.params.merged(**PlanRequest(horizon=3).overrides()).discount == 0.85
    assert spec.params.merged(**PlanRequest(discount=0.5).overrides()).discount == 0.5


@pytest.mark.parametrize("space, occupancy, expected", [
    (DRONE, "learned", 0.85), (DRONE, "geometric", 0.7), (DRONE, "shell_fill", 0.7),
    (PLANAR, "learned", 1.0), (PLANAR, "geometric", 1.0)])
def test_a_drone_with_the_learned_model_gets_a_longer_look_ahead_by_default(space, occupancy, expected):
    assert default_discount(space.kind, occupancy) == expected
    spec = SessionSpec(bounds=BOUNDS, action_space=space, planner=PlannerOptions(occupancy=occupancy))
    assert spec.params.discount == expected
    assert SessionSpec.model_validate(spec.model_dump()).params.discount == expected  # journaled as resolved
    given = SessionSpec(bounds=BOUNDS, action_space=space, params=PlanParams(discount=0.5),
                        planner=PlannerOptions(occupancy=occupancy))
    assert given.params.discount == 0.5


def test_the_bench_keys_a_learned_drone_run_with_the_discount_it_ran_at():
    from magician.simulator.bench.config import PlannerSettings

    assert PlannerSettings(occupancy="learned").on_robot("drone_grid").discount == MODEL_DISCOUNT[("drone_grid", "learned")]
    assert PlannerSettings().on_robot("drone_grid").discount == ROBOT_DISCOUNT["drone_grid"]
    assert PlannerSettings(occupancy="learned", discount=0.7).on_robot("drone_grid").discount == 0.7
