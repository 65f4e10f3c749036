"""Frames of a scene as a simulated dome sees it at any pose: BGR uint8 at the scene's size.

Geometry is exact: everything is drawn where `geometry.camera.project` puts its 3-D points. The
ideal (distortion-free) image is painted first and the camera's lens distortion applied at the
end by remapping. The ground plane z = 0 is painted per pixel from its ray-ground intersection
with seeded multi-scale noise, each scale faded out where the pixel's footprint on the ground
is too large to show it, so the texture neither aliases nor shimmers under small rotations
(registration relies on that); distant ridges are vertical planes with a smooth crest; the sky
is a gradient in elevation. Poles, markers, obstacles and conductors are convex polygons
composited with their pixel coverage (exact across, 16 sub-scanlines down) and painted far to
near; box faces carry a texture fixed to the face; tree crowns are shaded, leafy discs.

A static frame is rendered once per pose and cached (about 1 s; 0.15 s when only obstacles
changed, see `Renderer.with_scene`); `render` then adds only sensor noise (a few ms).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from typing import Generic, TypeVar

import cv2
import numpy as np
from scipy.special import ndtri

from towerwatch.geometry.camera import Camera
from towerwatch.sim.board_images import _ideal_from_distorted_maps
from towerwatch.sim.render_common import F32 as F32
from towerwatch.sim.render_common import NEAR_M as NEAR_M
from towerwatch.sim.render_common import Array as Array
from towerwatch.sim.render_common import Image as Image
from towerwatch.sim.render_common import _f32
from towerwatch.sim.render_ground import _background, _Textures
from towerwatch.sim.render_objects import _draw_crown, _fill, _Poly, _primitives
from towerwatch.sim.scene import Scene


def camera_key(cam: Camera) -> bytes:
    """The pose's cache key: the camera's parameters, byte for byte."""
    return b"".join(np.ascontiguousarray(a).tobytes() for a in (cam.K, cam.dist, cam.R, cam.t))


T = TypeVar("T")


class _Lru(Generic[T]):
    """A small thread-safe least-recently-used cache."""

    def __init__(self, size: int) -> None:
        self._size = size
        self._items: OrderedDict[bytes, T] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: bytes) -> T | None:
        with self._lock:
            if key not in self._items:
                return None
            self._items.move_to_end(key)
            return self._items[key]

    def put(self, key: bytes, value: T) -> None:
        with self._lock:
            self._items[key] = value
            self._items.move_to_end(key)
            while len(self._items) > self._size:
                self._items.popitem(last=False)


def _look(scene: Scene) -> tuple[object, ...]:
    """What the background (ground, ridges, sky) of a scene depends on, besides the pose."""
    a = scene.appearance
    return (
        a.seed,
        a.texture_scale_m,
        a.grass_rgb,
        a.soil_rgb,
        a.sky_horizon_rgb,
        a.sky_zenith_rgb,
        a.haze_m,
        scene.ridges,
        scene.image_size,
    )


class _Shared:
    """What renderers of scenes with one look share: textures, backgrounds, lens maps."""

    def __init__(self, scene: Scene) -> None:
        self.key = _look(scene)
        self._appearance = scene.appearance
        self._lock = threading.Lock()
        self._textures: _Textures | None = None
        self.backgrounds: _Lru[F32] = _Lru(4)
        self.lens_maps: _Lru[tuple[F32, F32]] = _Lru(2)

    def textures(self) -> _Textures:
        with self._lock:
            if self._textures is None:
                self._textures = _Textures(self._appearance)
            return self._textures


# 256 equiprobable standard-normal quantiles: sensor noise from random bytes through cv2.LUT
_NORMAL_QUANTILES = ndtri((np.arange(256) + 0.5) / 256.0)
DRAFT_SCALE = 0.25  # draft frames are painted at this fraction of the size, then enlarged


class Renderer:
    """Renders a scene for any Camera (GCS -> pixels); thread-safe, caches static frames by pose.

    The first frame at a pose costs about a second (ground texture, objects); later frames at
    that pose cost only the sensor noise. `draft=True` paints a quick low-resolution frame,
    for a camera in motion.
    """

    def __init__(self, scene: Scene, cache_size: int = 8, _shared: _Shared | None = None) -> None:
        self._scene = scene
        self._cache_size = cache_size
        self._shared = _shared if _shared is not None else _Shared(scene)
        self._frames: _Lru[Image] = _Lru(cache_size)
        self._drafts: _Lru[Image] = _Lru(2)
        sigma = scene.appearance.noise_sigma
        self._noise_lut = (_NORMAL_QUANTILES * sigma).astype(np.float32)

    @property
    def scene(self) -> Scene:
        """The scene this renderer draws."""
        return self._scene

    def with_scene(self, scene: Scene) -> Renderer:
        """A renderer of a changed scene, reusing textures and backgrounds when the look holds.

        Moving an obstacle (a crane driving in) then costs only the objects, not the ground:
        a new pose's first frame takes about 0.2 s instead of 1 s.
        """
        same = _look(scene) == self._shared.key
        return Renderer(scene, self._cache_size, self._shared if same else None)

    def has_frame(self, camera: Camera) -> bool:
        """Whether the full frame at this pose is painted (rendering it costs only the noise)."""
        return self._frames.get(camera_key(camera)) is not None

    def static_frame(self, camera: Camera, draft: bool = False) -> Image:
        """The noise-free frame (read-only, cached by pose) the camera sees."""
        key = camera_key(camera)
        cache = self._drafts if draft else self._frames
        frame = cache.get(key)
        if frame is None:
            frame = self._paint(camera, DRAFT_SCALE if draft else 1.0)
            frame.setflags(write=False)
            cache.put(key, frame)
        return frame

    def render(
        self,
        camera: Camera,
        rng: np.random.Generator | None = None,
        t_s: float = 0.0,
        draft: bool = False,
    ) -> Image:
        """The frame the camera sees (BGR uint8), with sensor noise drawn from rng if given.

        `t_s` is the scene time in seconds; the scene is static, so it does not change the
        image yet.
        """
        del t_s  # reserved for animated scenes (swaying vegetation)
        frame = self.static_frame(camera, draft)
        if rng is None or self._scene.appearance.noise_sigma <= 0:
            return frame.copy()
        idx = np.frombuffer(rng.bytes(frame.size), dtype=np.uint8).reshape(frame.shape)
        noise = cv2.LUT(idx, self._noise_lut)
        return np.asarray(cv2.add(frame, noise, dtype=cv2.CV_8U), dtype=np.uint8)

    def _paint(self, camera: Camera, scale: float) -> Image:
        """The static frame at a pose, painted at `scale` of the image size."""
        W, H = self._scene.image_size
        size = (round(W * scale), round(H * scale))
        S = np.array(
            [[scale, 0.0, 0.5 * scale - 0.5], [0.0, scale, 0.5 * scale - 0.5], [0.0, 0.0, 1.0]]
        )  # full-size pixel -> scaled pixel (pixel centres)
        ideal = Camera.trusted(S @ camera.K, np.zeros(5), camera.R, camera.t)
        textures = self._shared.textures()
        bg_key = camera_key(ideal)
        background = self._shared.backgrounds.get(bg_key)
        if background is None:
            background = _background(ideal, size, self._scene, textures)
            background.setflags(write=False)
            if scale == 1.0:
                self._shared.backgrounds.put(bg_key, background)
        img = background.copy()
        for prim in _primitives(self._scene, ideal):
            if isinstance(prim, _Poly):
                _fill(img, prim, textures.leaves)
            else:
                _draw_crown(img, prim, textures.leaves)
        blur = self._scene.appearance.blur_px * scale
        if blur > 0.2:
            img = _f32(cv2.GaussianBlur(img, (0, 0), blur))
        if scale != 1.0:
            img = _f32(cv2.resize(img, (W, H), interpolation=cv2.INTER_LINEAR))
        if np.any(camera.dist):
            lens_key = camera.K.tobytes() + camera.dist.tobytes()
            maps = self._shared.lens_maps.get(lens_key)
            if maps is None:
                maps = _ideal_from_distorted_maps(camera, self._scene.image_size)
                self._shared.lens_maps.put(lens_key, maps)
            img = _f32(
                cv2.remap(img, maps[0], maps[1], cv2.INTER_LINEAR, None, cv2.BORDER_REPLICATE)
            )
        out: Image = np.clip(img + 0.5, 0, 255).astype(np.uint8)
        return out
