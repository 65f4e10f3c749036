"""Simulated rain: washed out, streaked, different in every frame."""

from __future__ import annotations

import numpy as np
import pytest

from towerwatch.sim.weather import rain


def test_rain_washes_the_scene_and_streaks_it_anew_each_frame() -> None:
    scene = np.tile(np.linspace(0, 255, 640, dtype=np.uint8), (360, 1))[..., None].repeat(3, 2)
    a = rain(scene, np.random.default_rng(1), 400)
    b = rain(scene, np.random.default_rng(2), 400)
    assert a.shape == scene.shape and a.dtype == np.uint8
    # Contrast falls (spray), bright streaks stand out, and no two frames agree.
    assert np.std(a.astype(float)) < np.std(scene.astype(float))
    flat = np.full((360, 640, 3), 120, np.uint8)  # spray lifts it a little; streaks by 20-70
    streaked = rain(flat, np.random.default_rng(1), 40).astype(float) > 138
    assert 0.005 < np.mean(streaked) < 0.2
    other = rain(flat, np.random.default_rng(2), 40).astype(float) > 138
    assert np.mean(streaked & other) < 0.5 * np.mean(streaked)  # streaks fall elsewhere
    assert not np.array_equal(a, b)
    heavy = rain(scene, np.random.default_rng(1), 2500)
    assert np.std(heavy.astype(float)) < np.std(a.astype(float))
    assert rain(scene[..., 0], np.random.default_rng(1), 10).ndim == 2  # grey frames too


def test_no_rain_is_only_sensor_noise_and_negative_rain_is_refused() -> None:
    scene = np.full((100, 100, 3), 120, np.uint8)
    dry = rain(scene, np.random.default_rng(0), 0)
    assert abs(float(dry.mean()) - 120.0) < 0.5 and float(dry.std()) < 4.0
    with pytest.raises(ValueError, match="drops"):
        rain(scene, np.random.default_rng(0), -1)
