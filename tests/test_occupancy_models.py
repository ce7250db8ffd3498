"""The occupancy seam (issue 11): the registry, the fixed output rules of every model, shell_fill's
shell and columns, the incremental feature grid, weights files, training, and the choice per
session over the wire."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import torch
import trimesh

from magician.client import InvalidArgument
from magician.schemas import DEFAULT_OCCUPANCY_WEIGHTS, Box, Intrinsics, PlannerOptions, pose_from_angles
from magician.service.gaussians import build_gaussians
from magician.service.occupancy import (
    OCCUPANCY_REGISTRY, DEFAULT_WEIGHTS, GeometricOccupancy, LearnedOccupancy, ObservedFrame, ShellFillOccupancy,
    ShellFillParameters, WeightsError, create_occupancy, load_weights, save_weights, shared_weights,
)
from magician.service.occupancy.features import CHANNELS, FeatureGrid, point_features
from magician.service.occupancy.learned import recorded_prediction
from magician.service.occupancy.network import OccupancyUNet
from magician.service.proxies import ProxyPoints
from magician.simulator.sensor import DepthSensor

K = Intrinsics.from_vertical_fov(64, 48)
BOUNDS = Box(min=(-4.0, -8.0, 0.0), max=(14.0, 8.0, 10.0))
RANGE = 30.0
AUROC_FLOOR = 0.74
"""Occluded-cell AUROC the shipped weights must reach on the held-out snapshots (the frames at the
held-out scene's first 2 and 5 start poses: no planner picks them), judged on the labels the weights
were trained for. On 2026-12-23 unet_v2 (sheet labels) measured 0.790 against geometric's 0.636;
unet_v1 (solid labels) 0.882 against 0.678. The snapshots of a random episode, used before, moved
between 0.79 and 0.94 on the same weights as the action space and the collision test changed."""
UNSEEN_AUROC_FLOOR = 0.80
"""The same for never-seen points, for weights that predict them (unet_v2: 0.903; every model that
leaves them at 0.5 scores 0.5)."""


def block_scene() -> trimesh.Trimesh:
    """A 4 x 6 x 5 m block standing on a ground slab."""
    block = trimesh.creation.box(extents=(4.0, 6.0, 5.0))
    block.apply_translation((7.0, 0.0, 2.5))
    ground = trimesh.creation.box(extents=(40.0, 40.0, 0.2))
    ground.apply_translation((0.0, 0.0, -0.1))
    return trimesh.util.concatenate([block, ground])


def observe_frames(proxies: ProxyPoints, model, poses) -> None:
    sensor = DepthSensor(block_scene(), K, max_range=RANGE)
    for pose in poses:
        update = proxies.integrate(sensor.render(pose), K, pose, RANGE)
        swept = proxies.sweep(pose[:3, 3], pose[:3, 3], 0.5)
        if model is not None:
            model.observe(proxies, ObservedFrame(update, swept, pose))


SIDE = pose_from_angles((0.0, 0.0, 2.5), 0.0, 0.0)  # level, looking at the block along +X
ABOVE = pose_from_angles((2.0, 0.0, 9.0), math.radians(-50.0), 0.0)  # looking down at the roof


@pytest.fixture(scope="module")
def seen_block() -> ProxyPoints:
    proxies = ProxyPoints.create(BOUNDS, 20_000, 0)
    observe_frames(proxies, None, [SIDE, ABOVE])
    return proxies


def tiny_weights(path, version_offset: int = 0):
    torch.manual_seed(0)
    net = OccupancyUNet(len(CHANNELS), (4, 8, 8))
    save_weights(path, net, temperature=1.0)
    if version_offset:
        payload = torch.load(path, weights_only=True)
        payload["metadata"]["feature_version"] += version_offset
        torch.save(payload, path)
    return path


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    weights = tiny_weights(tmp_path_factory.mktemp("w") / "tiny.pt")
    return {"geometric": GeometricOccupancy(), "shell_fill": ShellFillOccupancy(),
            "learned": LearnedOccupancy(load_weights(weights))}


@pytest.mark.parametrize("name", ["geometric", "shell_fill", "learned"])
def test_every_model_obeys_the_output_rules(seen_block, models, name):
    occupancy = models[name].predict(seen_block)
    assert occupancy.dtype == torch.float32 and occupancy.shape == (len(seen_block),)
    assert float(occupancy.min()) >= 0.0 and float(occupancy.max()) <= 1.0
    assert bool((occupancy[seen_block.carved] == 0).all())
    never = (seen_block.n_in_frustum == 0) & ~seen_block.carved  # swept points are free even if unseen
    assert bool(never.any()) and bool((occupancy[never] == 0.5).all())
    gaussians = build_gaussians(seen_block, occupancy)
    assert bool((gaussians.opacities > 0.5).all()) and torch.equal(gaussians.opacities, occupancy[gaussians.proxy_index])


def test_registry_serves_every_model_name_and_unknown_weights_are_refused():
    assert set(OCCUPANCY_REGISTRY) == {"geometric", "shell_fill", "learned"}
    assert isinstance(create_occupancy(PlannerOptions(occupancy="shell_fill")), ShellFillOccupancy)
    with pytest.raises(WeightsError, match="no occupancy weights named 'nope'"):
        create_occupancy(PlannerOptions(occupancy="learned", occupancy_weights="nope"))


def test_shell_fill_fills_the_shell_and_the_column_under_a_roof(seen_block):
    p = ShellFillParameters(thickness_factor=1.0, p_shell=0.9, p_column=0.8, p_rest=0.3)
    occupancy = ShellFillOccupancy(p).predict(seen_block)
    pos = seen_block.positions
    query = (seen_block.n_in_frustum > 0) & ~seen_block.carved
    inside = (pos[:, 0] > 5.0) & (pos[:, 0] < 9.0) & (pos[:, 1].abs() < 3.0) & (pos[:, 2] > 0.3) & (pos[:, 2] < 5.0)
    deep = inside & query & (seen_block.occlusion_depth > 1.0 * seen_block.spacing)
    deep &= (pos[:, 0] > 6.0) & (pos[:, 0] < 8.0) & (pos[:, 1].abs() < 2.0)  # central columns: their roof is seen
    assert bool(deep.any())
    # Deep inside the block, under the roof seen from above: the column value.
    assert bool((occupancy[deep] >= 0.8).all())
    # The shell right behind the seen face.
    shell = query & (seen_block.occlusion_depth <= seen_block.spacing)
    assert bool(shell.any()) and torch.allclose(occupancy[shell], torch.tensor(0.9))
    # Without the view from above there is no roof: the deep points fall back to p_rest.
    side_only = ProxyPoints.create(BOUNDS, 20_000, 0)
    observe_frames(side_only, None, [SIDE])
    occ = ShellFillOccupancy(p).predict(side_only)
    deep_side = inside & (side_only.n_in_frustum > 0) & ~side_only.carved & (side_only.occlusion_depth > 2 * side_only.spacing)
    deep_side &= side_only.positions[:, 2] > 1.0  # above the ground's own columns
    assert bool(deep_side.any()) and torch.allclose(occ[deep_side], torch.tensor(0.3))


def test_occlusion_depth_is_the_least_depth_behind_the_surface(seen_block):
    d = seen_block.occlusion_depth
    behind = seen_block.n_behind > 0
    assert bool(torch.isfinite(d[behind]).all()) and bool(torch.isinf(d[seen_block.n_behind == 0]).all())
    # A point 3 m behind the block's front face (x = 5) seen only from the side lies ~3 m deep.
    pos = seen_block.positions
    row = behind & (pos[:, 1].abs() < 1.0) & (pos[:, 2] > 1.5) & (pos[:, 2] < 2.5) & (pos[:, 0] > 7.5) & (pos[:, 0] < 8.5)
    assert bool(row.any()) and 1.5 < float(d[row].median()) < 4.5


def test_hidden_gaussians_inside_a_filled_volume_are_dropped(seen_block):
    full = ShellFillOccupancy(ShellFillParameters(thickness_factor=100.0, p_shell=0.9)).predict(seen_block)
    gaussians = build_gaussians(seen_block, full, drop_hidden=True)
    assert len(build_gaussians(seen_block, full)) == int((full > 0.5).sum())  # unless asked, every one stays
    occupied = int((full > 0.5).sum())
    assert 0 < len(gaussians) < occupied  # the interior of the block is gone, its skin stays


def test_prediction_is_cached_until_a_frame_arrives_and_the_grid_stays_exact(tmp_path):
    model = LearnedOccupancy(load_weights(tiny_weights(tmp_path / "t.pt")))
    proxies = ProxyPoints.create(BOUNDS, 8_000, 1)
    observe_frames(proxies, model, [SIDE])
    first = model.predict(proxies)
    assert model.predict(proxies) is first  # no frame since: the same tensor, no new run
    observe_frames(proxies, model, [ABOVE, pose_from_angles((1.0, 3.0, 3.0), math.radians(-20.0), math.radians(-15.0))])
    second = model.predict(proxies)
    assert second is not first
    assert torch.allclose(model._grid.rows, point_features(proxies))  # updated in place == recomputed
    fresh = LearnedOccupancy(model.weights).predict(proxies)  # unbound proxies: computed from scratch
    assert torch.allclose(second, fresh)


def test_weights_round_trip_with_weights_only_and_a_wrong_version_is_refused(tmp_path, seen_block):
    path = tiny_weights(tmp_path / "a.pt")
    weights = load_weights(path)
    volume = FeatureGrid(seen_block).volume()
    torch.manual_seed(0)
    reference = OccupancyUNet(len(CHANNELS), (4, 8, 8)).eval()
    with torch.inference_mode():
        expected = torch.sigmoid(reference(volume[None])[0])
    got = LearnedOccupancy(weights).predict(seen_block).reshape(seen_block.lattice_shape)
    query = ((seen_block.n_in_frustum > 0) & ~seen_block.carved).reshape(seen_block.lattice_shape)
    assert torch.allclose(got[query], expected[query], atol=1e-6)
    with pytest.raises(WeightsError, match="feature version 2"):
        load_weights(tiny_weights(tmp_path / "b.pt", version_offset=1))
    (tmp_path / "c.pt").write_bytes(b"not a torch file")
    with pytest.raises(WeightsError, match="cannot read"):
        load_weights(tmp_path / "c.pt")


def test_shipped_weights_load_and_reproduce_the_recorded_prediction(seen_block):
    weights = shared_weights(DEFAULT_WEIGHTS)
    assert weights.metadata["feature_version"] == 1 and weights.metadata["channels"] == list(CHANNELS)
    recorded = weights.metadata["recorded_prediction"]
    assert np.allclose(recorded_prediction(weights), recorded, atol=1e-5)
    occupancy = LearnedOccupancy(weights).predict(seen_block)
    assert float(occupancy.min()) >= 0.0 and float(occupancy.max()) <= 1.0


def test_a_tiny_training_run_lowers_the_loss():
    from magician.training.dataset import to_sample
    from magician.training.fit import TrainConfig, train_network
    from magician.training.scenes import labelled_scene
    from magician.training.snapshots import run_episode

    t0 = time.perf_counter()
    snapshots = run_episode(labelled_scene("statue", 1003, yaw=0.4, scale=0.9), "random", 0.25, 1003, steps=(0, 2, 4))
    samples = [to_sample(s) for s in snapshots]
    _, losses = train_network(samples, TrainConfig(steps=40, crop=16, widths=(8, 16, 16), lr=5e-3), progress=False)
    assert np.mean(losses[-10:]) < np.mean(losses[:10])
    print(f"tiny training: {time.perf_counter() - t0:.1f} s, loss {np.mean(losses[:10]):.3f} -> {np.mean(losses[-10:]):.3f}")


@pytest.mark.parametrize("occupancy", ["shell_fill", "learned"])
def test_the_model_is_chosen_per_session_over_the_wire(client, small_spec, frame, occupancy):
    spec = small_spec(strategy="magician", planner=PlannerOptions(occupancy=occupancy))
    with client.create_session(spec) as session:
        session.observe(*frame(spec, 6.0))
        plan = session.plan()
        assert plan.status.value in ("ok", "explored") and len(plan.actions) > 0


def test_unknown_weights_are_invalid_argument_over_the_wire(client, small_spec):
    spec = small_spec(planner=PlannerOptions(occupancy="learned", occupancy_weights="missing_weights"))
    with pytest.raises(InvalidArgument, match="no occupancy weights named 'missing_weights'"):
        client.create_session(spec)


def test_shipped_weights_beat_the_geometric_model_on_a_fixed_held_out_snapshot_set():
    """A floor on what the shipped model must do on data it never saw: views of the held-out
    generator (benchmark seed 0) from its fixed start poses."""
    from magician.training.quality import quality_table
    from magician.training.scenes import HELD_OUT_KIND, labelled_scene
    from magician.training.snapshots import start_pose_snapshots

    weights = shared_weights(DEFAULT_WEIGHTS)
    target = weights.metadata.get("target", "solid")  # judged on what it was trained to call occupied
    snapshots = start_pose_snapshots(labelled_scene(HELD_OUT_KIND, 0), 0.5, 0)
    table = quality_table(snapshots, {"geometric": GeometricOccupancy(), "learned": LearnedOccupancy(weights)}, target)
    learned, geometric = table["learned"]["occluded"], table["geometric"]["occluded"]
    print(f"occluded AUROC ({target}): learned {learned['auroc']:.3f}, geometric {geometric['auroc']:.3f}; never seen: "
          f"learned {table['learned']['never_seen']['auroc']:.3f}")
    assert learned["n"] > 500
    assert learned["auroc"] >= AUROC_FLOOR and learned["auroc"] > geometric["auroc"]
    if weights.unseen_reach > 0:  # it predicts never-seen points near seen ones: better than the prior's 0.5
        assert table["learned"]["never_seen"]["auroc"] >= UNSEEN_AUROC_FLOOR


def test_unseen_reach_predicts_never_seen_points_near_seen_ones_and_only_those(tmp_path, seen_block):
    from magician.service.occupancy.base import near_seen, predicted

    torch.manual_seed(0)
    path = tmp_path / "reach.pt"
    save_weights(path, OccupancyUNet(len(CHANNELS), (4, 8, 8)), temperature=1.0, unseen_reach=2)
    weights = load_weights(path)
    assert weights.unseen_reach == 2 and weights.metadata["predict_unseen"] is True
    occupancy = LearnedOccupancy(weights).predict(seen_block)
    near = near_seen(seen_block, 2) & ~seen_block.carved
    far = (seen_block.n_in_frustum == 0) & ~seen_block.carved & ~near
    assert bool(near.any()) and bool(far.any())
    assert bool((occupancy[far] == 0.5).all())
    assert float((occupancy[near] != 0.5).float().mean()) > 0.99  # the network's, not the prior
    assert bool((occupancy[seen_block.carved] == 0).all())
    # Within reach means within 2 cells of a seen cell along every axis of the lattice.
    seen = (seen_block.n_in_frustum > 0).reshape(seen_block.lattice_shape)
    i, j, k = (int(v) for v in np.argwhere(near.reshape(seen_block.lattice_shape).numpy())[0])
    assert bool(seen[max(i - 2, 0):i + 3, max(j - 2, 0):j + 3, max(k - 2, 0):k + 3].any())
    assert torch.equal(predicted(seen_block, 2), (seen_block.n_in_frustum > 0) & ~seen_block.carved | near)
    assert torch.equal(predicted(seen_block, 0), (seen_block.n_in_frustum > 0) & ~seen_block.carved)


def test_sheet_labels_are_the_band_around_the_true_surface_without_the_inside():
    from magician.training.dataset import snapshot_labels
    from magician.training.scenes import labelled_scene
    from magician.training.snapshots import start_pose_snapshots

    snapshot = start_pose_snapshots(labelled_scene("castle", 1001), 0.25, 1001, counts=(1,))[0]
    solid, sheet = snapshot_labels(snapshot, "solid"), snapshot_labels(snapshot, "sheet")
    assert sheet.any() and not (sheet & ~solid).any()  # the band is part of the solid labels
    assert (solid & ~sheet).any()  # the inside of thick walls and of the ground is not a sheet
    with pytest.raises(ValueError, match="expected one of solid, sheet, visible"):
        snapshot_labels(snapshot, "hollow")


def test_visible_labels_leave_out_the_faces_no_camera_sees(tmp_path):
    from magician.training.cli import add_visible_distances
    from magician.training.dataset import snapshot_labels
    from magician.training.scenes import labelled_scene
    from magician.training.snapshots import load_snapshots, save_snapshots, start_pose_snapshots

    labelled = labelled_scene("bridge", 1001)
    snapshot = start_pose_snapshots(labelled, 0.25, 1001, counts=(1,))[0]
    sheet, visible = snapshot_labels(snapshot, "sheet"), snapshot_labels(snapshot, "visible")
    assert visible.any()
    assert float(sheet[visible].mean()) > 0.95  # what a camera sees lies on the true surface
    # The ground runs on under the bridge's abutments: a true surface that no allowed camera sees.
    hidden = sheet & ~visible
    assert hidden.sum() > 0.1 * sheet.sum()
    positions = snapshot.proxies().positions.numpy()
    assert bool(labelled.contains(positions[hidden] + np.array([0.0, 0.0, 0.5 * snapshot.proxies().spacing])).mean() > 0.5)
    # A file written before visible labels existed gets them from the 'labels' stage, the same values.
    snapshot.visible_distance, expected = None, snapshot.visible_distance
    save_snapshots(tmp_path / "old.npz", [snapshot])
    with pytest.raises(ValueError, match="run the 'labels' stage"):
        snapshot_labels(load_snapshots(tmp_path / "old.npz")[0], "visible")
    snapshot.meta.update(yaw=0.0, scale=1.0)
    save_snapshots(tmp_path / "old.npz", [snapshot])
    add_visible_distances(tmp_path / "old.npz")
    assert np.array_equal(load_snapshots(tmp_path / "old.npz")[0].visible_distance, expected)


def test_the_data_stage_writes_the_same_snapshots_in_two_worker_processes_as_in_one(tmp_path):
    from magician.training.cli import EpisodePlan, generate
    from magician.training.snapshots import load_snapshots

    plans = [EpisodePlan("train", "statue", 1003, "random", 0.25, 0.4, 0.9, (0, 2)),
             EpisodePlan("val", "castle", 1004, "frontier", 0.25, 1.0, 1.1, (0, 2))]
    generate(plans, tmp_path / "one", progress=False)
    generate(plans, tmp_path / "two", progress=False, jobs=2)
    for plan in plans:
        one = load_snapshots(tmp_path / "one" / plan.split / plan.filename)
        two = load_snapshots(tmp_path / "two" / plan.split / plan.filename)
        assert [s.meta["step"] for s in one] == [0, 2] == [s.meta["step"] for s in two]
        for a, b in zip(one, two):
            assert np.array_equal(a.labels, b.labels) and np.array_equal(a.true_distance, b.true_distance)
            assert all(np.array_equal(a.state[k], b.state[k]) for k in a.state)
        assert one[-1].state["n_in_frustum"].any()  # the episode observed something


def test_second_round_episodes_are_driven_by_magician_imagining_with_the_given_weights(tmp_path):
    import dataclasses

    from magician.service.occupancy.learned import SHIPPED_WEIGHTS_DIR
    from magician.training.cli import generate, second_round_plan, training_plan
    from magician.training.snapshots import load_snapshots

    weights = SHIPPED_WEIGHTS_DIR / f"{DEFAULT_OCCUPANCY_WEIGHTS}.pt"
    second = second_round_plan(0, 2, weights)
    assert {p.strategy for p in second} == {"magician"} and {p.split for p in second} == {"train"}
    assert not {(p.kind, p.seed) for p in second} & {(p.kind, p.seed) for p in training_plan(0, 3, 1)}
    plan = dataclasses.replace(next(p for p in second if p.kind == "statue"), density=0.25, steps=(0, 3))
    geometric = dataclasses.replace(plan, weights=None)
    assert plan.filename != geometric.filename and DEFAULT_OCCUPANCY_WEIGHTS in plan.filename
    generate([plan, geometric], tmp_path, progress=False)
    learned, plain = (load_snapshots(tmp_path / "train" / p.filename) for p in (plan, geometric))
    assert [s.meta["step"] for s in learned] == [0, 3]
    # the same scene, seed and start: only the model the look-ahead imagines with differs
    assert np.array_equal(learned[0].state["pose"], plain[0].state["pose"])
    assert not np.array_equal(learned[-1].state["pose"], plain[-1].state["pose"])


def test_mesh_files_are_scored_apart_with_sheet_labels_and_rebuilt_from_their_snapshots(tmp_path):
    """The held-out mesh files of issue 11 §4: an OBJ loaded as the bench loads it, an evaluation
    episode into OUT/meshes/, labelled by the distance to its surface only (a file has no inside
    test), and rebuilt from the snapshot's metadata for the gain ranking."""
    import dataclasses

    import trimesh

    from magician.training.cli import MESH_SPLIT, generate, mesh_evaluation_plan, scored_splits
    from magician.training.scenes import LABEL_BAND_FACTOR, labelled_from_meta, labelled_mesh
    from magician.training.snapshots import load_snapshots

    path = tmp_path / "plinth.obj"
    trimesh.util.concatenate([trimesh.creation.box(extents=(40, 40, 1)).apply_translation((0, 0, -0.5)),
                              trimesh.creation.box(extents=(6, 6, 9)).apply_translation((0, 0, 4.5))]).export(path)
    labelled = labelled_mesh(path)
    assert labelled.kind == "plinth" and labelled.scene.spec.robot == "drone"
    spacing = 0.5
    occupied, distance = labelled.truth(np.array([[3.0, 0.0, 4.0], [0.0, 0.0, 4.0], [10.0, 10.0, 5.0]]), spacing)
    assert occupied.tolist() == [True, False, False]  # on the face; inside the block (no inside test); in the air
    assert distance[0] <= LABEL_BAND_FACTOR < distance[1]

    (plan,) = mesh_evaluation_plan([path])
    plan = dataclasses.replace(plan, density=0.25, steps=(0, 2))
    assert plan.split == MESH_SPLIT and plan.strategy == "greedy" and plan.mesh == str(path.resolve())
    assert scored_splits(tmp_path / "out") == [("eval", "")]
    generate([plan], tmp_path / "out", progress=False)
    assert scored_splits(tmp_path / "out") == [("eval", ""), (MESH_SPLIT, "_meshes")]
    snapshots = load_snapshots(tmp_path / "out" / MESH_SPLIT / plan.filename)
    assert [s.meta["step"] for s in snapshots] == [0, 2] and all("covered" in s.state for s in snapshots)
    assert snapshots[-1].labels.any() and not snapshots[-1].labels.all()
    rebuilt = labelled_from_meta(snapshots[-1].meta, snapshots[-1].seed)
    assert rebuilt.scene.hash == labelled.scene.hash and rebuilt.kind == "plinth"
