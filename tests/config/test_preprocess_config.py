"""The per-view `[views.preprocess]` table: defaults, bounds, names, env overrides."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

import pytest

from towerwatch.config import ConfigError, config_from_dict, load_config

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
DEMO = CONFIGS / "demo.toml"
EXAMPLE = CONFIGS / "tower.example.toml"


def demo_with(table: dict[str, Any]) -> dict[str, Any]:
    with DEMO.open("rb") as fh:
        data = tomllib.load(fh)
    data["views"][0]["preprocess"] = table
    return data


def errors_of(data: dict[str, Any]) -> str:
    with pytest.raises(ConfigError) as info:
        config_from_dict(data, env={})
    return str(info.value)


def test_without_the_table_a_view_is_not_preprocessed() -> None:
    cfg = load_config(DEMO, env={})
    pre = cfg.views[0].preprocess
    assert (pre.frames, pre.anti_shake, pre.average, pre.defog, pre.denoise) == (
        1,
        True,
        "clipped",
        False,
        "off",
    )
    assert not pre.enabled


def test_the_table_is_read_per_view() -> None:
    cfg = config_from_dict(
        demo_with({"frames": 8, "anti_shake": False, "average": "median", "denoise": "nlm"}),
        env={},
    )
    pre = cfg.views[0].preprocess
    assert (pre.frames, pre.anti_shake, pre.average, pre.denoise) == (8, False, "median", "nlm")
    assert pre.enabled and not pre.defog


def test_the_example_config_preprocesses_its_first_view_only(tmp_path: Path) -> None:
    creds = tmp_path / "creds"
    creds.mkdir()
    for name in ("camera-left-password", "camera-right-password", "api-admin-key"):
        (creds / name).write_text(f"Zq7-very-secret-Xk2-{name}\n")
    cfg = load_config(EXAMPLE, env={"CREDENTIALS_DIRECTORY": str(creds)})
    first, second = cfg.views
    assert first.preprocess.frames == 4 and first.preprocess.enabled
    assert not second.preprocess.enabled


@pytest.mark.parametrize(
    ("table", "expected"),
    [
        ({"frames": 0}, "views[0].preprocess.frames: Input should be greater than or equal to 1"),
        ({"frames": 17}, "views[0].preprocess.frames: Input should be less than or equal to 16"),
        ({"frames": 2.5}, "views[0].preprocess.frames: Input should be a valid integer"),
        (
            {"average": "mode"},
            "views[0].preprocess.average: Input should be 'clipped', 'mean' or 'median'",
        ),
        (
            {"denoise": True},
            "views[0].preprocess.denoise: Input should be 'off', 'bilateral' or 'nlm'",
        ),
        ({"defog": "maybe"}, "views[0].preprocess.defog: Input should be a valid boolean"),
        ({"frame": 4}, "views[0].preprocess.frame: Extra inputs are not permitted"),
    ],
)
def test_refusals_name_the_key(table: dict[str, Any], expected: str) -> None:
    assert expected in errors_of(demo_with(table))


def test_env_overrides_reach_the_table_even_when_the_file_has_none() -> None:
    env = {
        "TOWERWATCH_VIEWS__0__PREPROCESS__FRAMES": "6",
        "TOWERWATCH_VIEWS__0__PREPROCESS__AVERAGE": "mean",
    }
    pre = load_config(DEMO, env=env).views[0].preprocess
    assert (pre.frames, pre.average) == (6, "mean")
    with pytest.raises(ConfigError) as info:
        load_config(DEMO, env={"TOWERWATCH_VIEWS__0__PREPROCESS__FRAMES": "99"})
    assert "views[0].preprocess.frames" in str(info.value)
    assert "TOWERWATCH_VIEWS__0__PREPROCESS__FRAMES" in str(info.value)
