"""Simulated rain: washed out, streaked, different in every frame."""

from __future__ import annotations

import numpy as np
import pytest

from towerwatch.sim.faults import Faults
from towerwatch.sim.weather import FOG_GREY, fog, rain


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


def test_fog_veils_the_scene_by_its_density_and_bad_densities_are_refused() -> None:
    scene = np.tile(np.linspace(0, 255, 640, dtype=np.uint8), (360, 1))[..., None].repeat(3, 2)
    rng = np.random.default_rng(3)
    for density in (0.0, 0.5, 0.9):
        veiled = fog(scene, rng, density).astype(float)
        # the scene's contrast shrinks by 1 - density; the veil pulls it to the fog's grey
        ratio = np.std(veiled[..., 0].mean(axis=0)) / np.std(scene[..., 0].mean(axis=0))
        assert ratio == pytest.approx(1.0 - density, abs=0.02)
    assert abs(float(fog(scene, rng, 1.0).mean()) - FOG_GREY) < 1.0
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="fog density"):
            fog(scene, rng, bad)
    faults = Faults()
    with pytest.raises(ValueError, match="fog_density"):
        faults.update({"fog_density": 2.0})
    faults.update({"fog_density": 0.4})
    assert faults.snapshot()["fog_density"] == 0.4
