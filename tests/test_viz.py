"""The live viewer (README "Live viewer"): recordings over real Zenoh, read back with rerun's own reader."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

rerun = pytest.importorskip("rerun", reason="the viewer tests need the viz extra (pip install 'magician[viz]')")

from magician.client import InvalidArgument  # noqa: E402
from magician.simulator import cli, demo  # noqa: E402
from magician.simulator.episode import EpisodeResult  # noqa: E402
from magician.simulator.viz import ENTITY_PATHS, TIMELINE, VizSpec, parse_viz_spec, recorded_entities  # noqa: E402

README = Path(__file__).resolve().parents[1] / "README.md"
STEPS = 5


def readme_entity_paths() -> list[str]:
    """The entity paths in the first column of the README's "Live viewer" table."""
    section = README.read_text().split("\n## Live viewer\n", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"^\| `([^`]+)` \|", section, flags=re.MULTILINE)


def logged(rrd: Path, entity: str, column: str) -> dict[int, np.ndarray]:
    """step -> the value of ``column`` (e.g. "Points3D:positions") logged at ``entity``, read with rerun."""
    from rerun.chunk import RrdReader

    values = {}
    for chunk in RrdReader(rrd).stream():
        if chunk.entity_path != "/" + entity:
            continue
        batch = chunk.to_record_batch()
        if column not in batch.schema.names or TIMELINE not in batch.schema.names:
            continue
        for step, value in zip(batch.column(TIMELINE).to_pylist(), batch.column(column).to_pylist()):
            if value is not None:
                values[step] = np.asarray(value, dtype=np.float64)
    return values


def ragged(value: np.ndarray) -> list[np.ndarray]:
    """Line strips read back as arrays of per-strip point lists."""
    return [np.asarray(strip, dtype=np.float64) for strip in value]


@pytest.fixture(scope="module")
def castle_run(daemon, tmp_path_factory) -> Path:
    """``magician-sim run --viz save:...``: a 5-step magician episode on the castle, over real Zenoh."""
    out = tmp_path_factory.mktemp("castle-run")
    rc = cli.main(["run", "--connect", daemon.endpoint, "--planner", daemon.planner, "--steps", str(STEPS),
                   "--out", str(out), "--viz", f"save:{out / 'live.rrd'}", "--no-progress",
                   "--cache-dir", str(tmp_path_factory.mktemp("gt-cache"))])
    assert rc == 0
    return out


def test_the_readme_lists_every_entity_the_viewer_logs():
    assert readme_entity_paths() == list(ENTITY_PATHS)


def test_a_recorded_episode_holds_every_entity_path_the_readme_lists(castle_run):
    entities = recorded_entities(castle_run / "live.rrd")
    missing = [path for path in readme_entity_paths() if path not in entities]
    assert not missing, f"not in the recording: {missing}; it holds {sorted(entities)}"
    assert "rerun.archetypes.Pinhole" in entities["world/camera"]
    assert entities["world/gaussians"] == {"rerun.archetypes.Points3D"}
    # Every frame is on the step timeline, with the coverage the result reports.
    result = EpisodeResult.load(castle_run / "result.json")
    coverage = logged(castle_run / "live.rrd", "coverage", "Scalars:scalars")
    assert sorted(coverage) == list(range(STEPS + 1))
    assert [float(coverage[k][0]) for k in range(STEPS + 1)] == pytest.approx(result.coverage)
    beams = logged(castle_run / "live.rrd", "world/plan/beams", "LineStrips3D:strips")
    assert beams and all(len(ragged(v)) >= 2 for v in beams.values()), "the plans brought their beams"


def test_replay_rebuilds_the_recording_without_planning_again(castle_run, client, daemon, tmp_path):
    plans_before = client.metrics().served.get("plan", 0)
    replay = tmp_path / "replay.rrd"
    rc = cli.main(["replay", str(castle_run), "--connect", daemon.endpoint, "--planner", daemon.planner,
                   "--viz", f"save:{replay}"])
    assert rc == 0
    assert client.metrics().served.get("plan", 0) == plans_before, "the replay asked for a plan"
    live = castle_run / "live.rrd"
    assert set(recorded_entities(replay)) == set(recorded_entities(live))
    for entity, column, tolerance in [("world/gaussians", "Points3D:positions", 0.0),
                                      ("world/map/points", "Points3D:positions", 0.0),
                                      ("world/camera", "Transform3D:translation", 0.0),
                                      ("coverage", "Scalars:scalars", 0.0)]:
        a, b = logged(live, entity, column), logged(replay, entity, column)
        assert sorted(a) == sorted(b), entity
        for step in a:
            np.testing.assert_allclose(b[step], a[step], atol=tolerance, err_msg=f"{entity} at step {step}")
    for entity in ("world/plan/beams", "world/plan/path"):  # plans.json keeps camera centres to the millimetre
        a, b = logged(live, entity, "LineStrips3D:strips"), logged(replay, entity, "LineStrips3D:strips")
        assert sorted(a) == sorted(b) and a, entity
        for step in a:
            for strip_a, strip_b in zip(ragged(a[step]), ragged(b[step]), strict=True):
                np.testing.assert_allclose(strip_b, strip_a, atol=1e-3, err_msg=f"{entity} at step {step}")


def test_replay_of_a_folder_without_a_run_is_a_clear_error(tmp_path, capsys):
    assert cli.main(["replay", str(tmp_path)]) == 2
    assert "is not a finished magician-sim run" in capsys.readouterr().err


def test_state_returns_the_imagined_gaussians_bounded(client, small_spec, frame):
    spec = small_spec()
    with client.create_session(spec) as session:
        before = session.state(include_gaussians=True)
        assert before.n_gaussians == 0 and before.gaussian_means.shape == (0, 3)
        session.observe(*frame(spec))
        plain = session.state()
        assert plain.n_gaussians is None and plain.gaussian_means is None, "only when asked for"
        full = session.state(include_gaussians=True, max_gaussians=1_000_000)
        n = full.n_gaussians
        assert n > 10 and full.gaussian_means.shape == (n, 3) and full.gaussian_means.dtype == np.float32
        assert full.gaussian_opacities.shape == (n,) and full.gaussian_novelty.shape == (n,)
        assert np.all((full.gaussian_opacities > 0.5) & (full.gaussian_opacities <= 1.0))
        assert set(np.unique(full.gaussian_novelty).tolist()) <= {0.0, 1.0}
        assert full.gaussian_scale > 0
        # The wall 5 m ahead was seen: its Gaussians are not novel, those beyond it are.
        assert 0 < full.gaussian_novelty.sum() < n
        bounded = session.state(include_gaussians=True, max_gaussians=7)
        assert bounded.n_gaussians == n and bounded.gaussian_means.shape == (7, 3)
        assert np.array_equal(bounded.gaussian_means, session.state(include_gaussians=True, max_gaussians=7).gaussian_means)
        assert all(any(np.array_equal(m, row) for row in full.gaussian_means) for m in bounded.gaussian_means)
        for bad in (0, 1_000_001):
            with pytest.raises(InvalidArgument, match="max_gaussians"):
                session.state(include_gaussians=True, max_gaussians=bad)


@pytest.mark.parametrize("value", ["bogus", "save:", "save:episode.txt", "serve:0", "serve:http", "file:x.rrd"])
def test_a_bad_viz_value_is_a_usage_error(value, capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["run", "--viz", value])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "argument --viz" in err and repr(value) in err, err


def test_good_viz_values_parse():
    assert parse_viz_spec("save:runs/a.rrd") == VizSpec("save", path=Path("runs/a.rrd"))
    assert parse_viz_spec("serve") == VizSpec("serve", port=0)
    assert parse_viz_spec("serve:9090") == VizSpec("serve", port=9090)


def test_without_rerun_viz_says_how_to_install_it(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "rerun", None)  # what `import rerun` meets without the extra
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["run", "--viz", "save:episode.rrd"])
    assert exit_info.value.code == 2
    assert "pip install 'magician[viz]'" in capsys.readouterr().err


def test_no_entry_point_imports_rerun_until_a_recording_opens():
    code = ("import sys; import magician.simulator.cli, magician.simulator.demo, magician.simulator.bench.cli, "
            "magician.simulator.viz, magician.simulator.replay, magician.simulator.viewer; "
            "magician.simulator.cli.build_parser(); magician.simulator.demo.build_parser(); "
            "assert 'rerun' not in sys.modules, 'rerun imported'")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_the_viewer_attaches_to_a_running_session_for_one_poll(client, daemon, small_spec, frame, tmp_path, capsys):
    spec = small_spec()
    with client.create_session(spec) as session:
        session.observe(*frame(spec))
        rrd = tmp_path / "viewer.rrd"
        args = ["viewer", "--connect", daemon.endpoint, "--planner", daemon.planner, "--session", session.id,
                "--viz", f"save:{rrd}", "--polls", "1"]
        assert demo.main(args + ["--token", session.token]) == 0
        entities = recorded_entities(rrd)
        assert {"world/camera", "world/trajectory", "world/map/points", "world/gaussians"} <= set(entities)
        positions = logged(rrd, "world/gaussians", "Points3D:positions")
        assert list(positions) == [0] and len(positions[0]) == session.state(include_gaussians=True).n_gaussians
        assert demo.main(args + ["--token", "not-the-token"]) == 1
        assert "PermissionDenied" in capsys.readouterr().err


@pytest.mark.slow  # a bench of two runs: scene, ground truth, two episodes
def test_the_bench_records_its_first_run_only(daemon, tmp_path):
    import json

    out, rrd = tmp_path / "bench", tmp_path / "bench.rrd"
    done = subprocess.run([sys.executable, "-m", "magician.simulator.bench", "--suite", "quick", "--scenes", "statue",
                           "--strategies", "random", "--starts", "2", "--steps", "2", "--no-novel-views",
                           "--connect", daemon.endpoint, "--planner", daemon.planner, "--out", str(out),
                           "--cache-dir", str(tmp_path / "gt-cache"), "--no-progress", "--viz", f"save:{rrd}"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    rows = {row["start"]: row for row in map(json.loads, (out / "results.jsonl").read_text().splitlines())}
    assert sorted(rows) == [0, 1] and rows[0]["coverage"] != rows[1]["coverage"]
    coverage = logged(rrd, "coverage", "Scalars:scalars")
    assert [float(coverage[k][0]) for k in sorted(coverage)] == pytest.approx(rows[0]["coverage"])
