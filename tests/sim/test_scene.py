"""The scene data model: built-in scenes load, files are validated, observations are seeded."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from towerwatch.geometry.camera import depth_m, project
from towerwatch.sim.observe import pole_markers, simulate_survey, true_cameras
from towerwatch.sim.scene import builtin_scene_names, load_scene


def test_paper_scene_matches_the_papers_set_up() -> None:
    s = load_scene("paper")
    left, right = true_cameras(s)
    assert np.linalg.norm(left.center_gcs - right.center_gcs) == pytest.approx(2.0)
    assert left.center_gcs[2] == pytest.approx(13.0)
    assert len(pole_markers(s)) == 100 and len(s.obstacles) == 9 and len(s.checkerboards) == 5
    X = np.array([m[2] for m in pole_markers(s)])
    for cam in (left, right):  # every marker is in front of and inside both images
        assert np.all(depth_m(cam, X) > 0)
        uv = project(cam, X)
        assert np.all((uv >= 0) & (uv < np.array(s.image_size)))


def test_builtin_scenes_are_listed() -> None:
    assert "paper" in builtin_scene_names()


def test_scene_file_with_unknown_key_is_refused(tmp_path: Path) -> None:
    doc = json.loads(
        (Path(__file__).parents[2] / "src/towerwatch/sim/scenes/paper.json").read_text()
    )
    doc["left"]["zoom_typo"] = 3
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="zoom_typo"):
        load_scene(str(path))


def test_unknown_scene_name_lists_the_builtins() -> None:
    with pytest.raises(FileNotFoundError, match="paper"):
        load_scene("no-such-scene")


def test_simulated_survey_is_deterministic_and_noisy_as_asked() -> None:
    s = load_scene("paper")
    a = simulate_survey(s, np.random.default_rng(4), 0.5)
    b = simulate_survey(s, np.random.default_rng(4), 0.5)
    assert a == b
    left, _ = true_cameras(s)
    ids, xyz, uv = a.arrays("left")
    err = uv - project(left, xyz)
    assert np.std(err) == pytest.approx(0.5, rel=0.15)
