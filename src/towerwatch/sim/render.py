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

import math
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Generic, TypeVar

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.special import ndtri

from towerwatch.geometry.camera import Camera
from towerwatch.geometry.conductor import Catenary
from towerwatch.sim.board_images import _ideal_from_distorted_maps
from towerwatch.sim.observe import pole_markers
from towerwatch.sim.scene import Appearance, Obstacle, Ridge, Scene

Array = NDArray[np.float64]
F32 = NDArray[np.float32]
Image = NDArray[np.uint8]

NEAR_M = 0.5  # geometry closer to the camera than this (depth) is clipped away
_TILE = 512  # side of a periodic 2-D noise tile, cells
_TABLE = 16384  # length of a periodic 1-D noise table, samples (remap needs < 32767)
_TABLE_LEVELS = 14  # blurred copies of a 1-D table, sigma 0.5 * (2**l - 1) samples


def _f32(a: object) -> F32:
    """An array as float32 (no copy when it is one already, e.g. from cv2)."""
    return np.asarray(a, dtype=np.float32)


def _bgr(rgb: tuple[int, int, int]) -> F32:
    """BGR float32 colour of an RGB tuple."""
    return np.array([rgb[2], rgb[1], rgb[0]], dtype=np.float32)


def _unit(v: Array) -> Array:
    n = float(np.linalg.norm(v))
    out: Array = v / n if n > 0 else v
    return out


def _periodic_noise(rng: np.random.Generator, shape: tuple[int, ...], sigma: float) -> Array:
    """Periodic Gaussian-filtered white noise, zero mean and unit variance."""
    spectrum = np.fft.fftn(rng.standard_normal(shape))
    for axis, n in enumerate(shape):
        f = np.fft.fftfreq(n).reshape([-1 if a == axis else 1 for a in range(len(shape))])
        spectrum = spectrum * np.exp(-2.0 * (math.pi * sigma * f) ** 2)
    out = np.fft.ifftn(spectrum).real
    out -= out.mean()
    res: Array = out / out.std()
    return res


@dataclass(frozen=True)
class _Octave:
    """One scale of isotropic ground noise: a periodic tile laid with a cell size and rotation."""

    cell_m: float
    cos: float
    sin: float
    offset: tuple[float, float]
    tile: F32


class _Table:
    """Periodic 1-D noise with pre-blurred levels, looked up filtered to a footprint."""

    def __init__(self, rng: np.random.Generator, spacing_m: float) -> None:
        base = sum((0.7**k) * _periodic_noise(rng, (_TABLE,), 2.0**k) for k in range(1, 10))
        base = np.asarray(base) / np.std(base)
        spectrum = np.fft.fft(base)
        f = np.fft.fftfreq(_TABLE)
        rows = []
        for level in range(_TABLE_LEVELS):
            sigma = 0.5 * (2.0**level - 1.0)
            rows.append(np.fft.ifft(spectrum * np.exp(-2.0 * (math.pi * sigma * f) ** 2)).real)
        rows.append(rows[-1])  # the last level may be read with a zero-weight neighbour
        self.table: F32 = np.asarray(rows, dtype=np.float32)
        self.spacing_m = spacing_m

    def lookup(self, coord_m: F32, footprint_m: F32) -> F32:
        """Values at coordinates (m), each low-passed to its pixel's footprint (m)."""
        map_x = _wrap(coord_m * np.float32(1.0 / self.spacing_m), _TABLE)
        level = np.log2(1.0 + footprint_m * np.float32(1.0 / self.spacing_m))
        map_y = np.minimum(level, np.float32(_TABLE_LEVELS - 1))
        return _f32(cv2.remap(self.table, map_x, map_y, cv2.INTER_LINEAR, None, cv2.BORDER_WRAP))


class _Textures:
    """Every seeded texture of one Appearance, built once."""

    def __init__(self, app: Appearance) -> None:
        rng = np.random.default_rng([app.seed, 20240611])
        s = app.texture_scale_m
        self.fine = [self._octave(rng, 0.03 * s * 2.0**k) for k in range(10)]  # 3 cm .. 15 m
        self.patches = [self._octave(rng, 6.0 * s * 2.0**k) for k in range(4)]  # 6 .. 48 m
        self.furrows = _Table(rng, 0.02 * s)  # fine variation across x (rows of a field)
        self.furrow_mod = _Table(rng, 0.3 * s)  # its slow modulation along y
        self.leaves = _periodic_noise(rng, (256, 256), 1.2).astype(np.float32)

    @staticmethod
    def _octave(rng: np.random.Generator, cell_m: float) -> _Octave:
        angle = rng.uniform(0.0, 2.0 * math.pi)
        tile = _periodic_noise(rng, (_TILE, _TILE), 1.1).astype(np.float32)
        offset = (float(rng.uniform(0, _TILE)), float(rng.uniform(0, _TILE)))
        return _Octave(cell_m, math.cos(angle), math.sin(angle), offset, tile)


def _wrap(a: F32, period: int) -> F32:
    """Coordinates reduced into the range cv2.remap accepts (it saturates beyond +-32767)."""
    lo, hi, _, _ = cv2.minMaxLoc(a)
    if -30000.0 < lo and hi < 30000.0:
        return a
    out: F32 = a - np.floor(a * np.float32(1.0 / period)) * np.float32(period)
    return out


@dataclass(frozen=True)
class _Footprint:
    """Per-pixel Jacobian of plane coordinates (a, b) (m) with respect to pixel (u, v)."""

    Jau: F32
    Jav: F32
    Jbu: F32
    Jbv: F32

    def extents(self) -> tuple[F32, F32]:
        """Extents (m) of each pixel's footprint along a and along b."""
        Fa: F32 = np.abs(self.Jau) + np.abs(self.Jav)
        Fb: F32 = np.abs(self.Jbu) + np.abs(self.Jbv)
        return Fa, Fb

    def taps(self) -> tuple[F32, F32, F32, F32]:
        """(a, b components and length of the long pixel axis, length of the short one), m.

        The long axis is v or u, whichever is longer on average (v for a camera looking
        across the ground, where depth runs down the image).
        """
        len_u = np.hypot(self.Jau, self.Jbu)
        len_v = np.hypot(self.Jav, self.Jbv)
        real = (len_u < 1e6) & (len_v < 1e6)  # masked pixels carry huge footprints
        if not real.any() or np.mean(len_v[real]) >= np.mean(len_u[real]):
            return self.Jav, self.Jbv, len_v, len_u
        return self.Jau, self.Jbu, len_u, len_v

    def rows(self, sl: slice) -> _Footprint:
        """The footprint of some rows."""
        return _Footprint(self.Jau[sl], self.Jav[sl], self.Jbu[sl], self.Jbv[sl])


def _runs(values: NDArray[np.int64]) -> Iterator[tuple[int, int, int]]:
    """(start, stop, value) of runs of equal values."""
    edges = np.flatnonzero(np.diff(values)) + 1
    starts = np.r_[0, edges]
    stops = np.r_[edges, values.size]
    for a, b in zip(starts, stops, strict=True):
        yield int(a), int(b), int(values[a])


def _iso_noise(octaves: list[_Octave], X: F32, Y: F32, fp: _Footprint) -> F32:
    """Sum of octaves at plane coordinates (m), each filtered to the pixel's footprint.

    The result has unit variance where every octave is sharp (see `_iso_layers`).
    """
    out = np.zeros(X.shape, dtype=np.float32)
    for layer in _iso_layers(octaves, X, Y, fp):
        out += layer
    out *= np.float32(1.0 / math.sqrt(len(octaves)))
    return out


def _iso_layers(
    octaves: list[_Octave], X: F32, Y: F32, fp: _Footprint, max_taps: int = 6
) -> list[F32]:
    """Each octave at plane coordinates (m), filtered to the pixel's footprint.

    An octave is averaged over taps spread along the footprint's long axis, at most
    `max_taps` of them, and faded out where the footprint is too wide (short axis over one
    cell) or too long (long axis over max_taps cells) to show it.
    """
    layers = []
    ta, tb, tlen, across = fp.taps()
    row_min_across = np.min(across, axis=1)
    row_min_tlen = np.min(tlen, axis=1)
    row_max_tlen = np.max(np.where(tlen < 1e6, tlen, 0.0), axis=1)
    for o in octaves:
        out = np.zeros(X.shape, dtype=np.float32)
        layers.append(out)
        inv = 1.0 / o.cell_m
        active = (row_min_across < 2.0 * o.cell_m) & (row_min_tlen < 2.0 * max_taps * o.cell_m)
        rows = np.flatnonzero(active)
        if rows.size == 0:
            continue
        sl = slice(int(rows[0]), int(rows[-1]) + 1)
        a0 = cv2.addWeighted(X[sl], o.cos * inv, Y[sl], o.sin * inv, o.offset[0])
        b0 = cv2.addWeighted(Y[sl], o.cos * inv, X[sl], -o.sin * inv, o.offset[1])
        da = cv2.addWeighted(ta[sl], o.cos * inv, tb[sl], o.sin * inv, 0.0)
        db = cv2.addWeighted(tb[sl], o.cos * inv, ta[sl], -o.sin * inv, 0.0)
        weight = np.clip(2.0 - across[sl] * np.float32(inv), 0.0, 1.0)
        weight *= np.clip(2.0 - tlen[sl] * np.float32(inv / max_taps), 0.0, 1.0)
        n_row = np.clip(np.ceil(row_max_tlen[sl] * inv), 1, max_taps).astype(np.int64)
        target = out[sl]
        for r0, r1, n in _runs(n_row):
            acc = np.zeros((r1 - r0, X.shape[1]), dtype=np.float32)
            for j in range(n):
                t = (j + 0.5) / n - 0.5
                a = _f32(cv2.addWeighted(a0[r0:r1], 1.0, da[r0:r1], t, 0.0))
                b = _f32(cv2.addWeighted(b0[r0:r1], 1.0, db[r0:r1], t, 0.0))
                acc += cv2.remap(
                    o.tile,
                    _wrap(a, _TILE),
                    _wrap(b, _TILE),
                    cv2.INTER_LINEAR,
                    None,
                    cv2.BORDER_WRAP,
                )
            acc *= np.float32(1.0 / n)
            cv2.accumulateProduct(weight[r0:r1], acc, target[r0:r1])
    return layers


def _crest_m(ridge: Ridge, x_m: F32) -> F32:
    """Crest height (m) of a ridge along x: a seeded sum of a few smooth waves."""
    rng = np.random.default_rng([ridge.seed, 77])
    out = np.zeros(x_m.shape, dtype=np.float32)
    norm = 0.0
    for k in range(5):
        amp = 0.55**k
        freq = (1.0 + rng.uniform(-0.2, 0.2)) * 2.0**k / ridge.wavelength_m
        out += np.float32(amp) * np.sin(
            np.float32(2 * math.pi * freq) * x_m + np.float32(rng.uniform(0, 2 * math.pi))
        )
        norm += amp
    res: F32 = np.float32(ridge.crest_m) + np.float32(ridge.relief_m / norm) * out
    return res


def _footprint(
    num_a: F32, num_b: F32, den: F32, ca: Array, cb: Array, cd: Array, k: float
) -> _Footprint:
    """Footprint of plane coordinates a = k num_a / den, b = k num_b / den.

    num_a, num_b and den are linear in (u, v) with gradients ca, cb, cd (u and v components).
    """
    ca0, ca1, cb0, cb1, cd0, cd1 = (float(c) for c in (*ca[:2], *cb[:2], *cd[:2]))
    g = np.float32(k) / (den * den)
    return _Footprint(
        ((ca0 * den - num_a * cd0) * g).astype(np.float32),
        ((ca1 * den - num_a * cd1) * g).astype(np.float32),
        ((cb0 * den - num_b * cd0) * g).astype(np.float32),
        ((cb1 * den - num_b * cd1) * g).astype(np.float32),
    )


def _background(cam: Camera, size: tuple[int, int], scene: Scene, tex: _Textures) -> F32:
    """Sky, ridges and textured ground of the ideal camera (K, R, t), BGR float32."""
    # rays that miss a surface carry inf/nan until masked out; that is expected here
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        return _paint_background(cam, size, scene, tex)


def _paint_background(cam: Camera, size: tuple[int, int], scene: Scene, tex: _Textures) -> F32:
    app = scene.appearance
    W, H = size
    C = cam.center_gcs
    M = cam.R.T @ np.linalg.inv(cam.K)  # pixel (u, v, 1) -> ray direction in GCS
    u = np.arange(W, dtype=np.float32)[None, :]
    v = np.arange(H, dtype=np.float32)[:, None]
    d = [np.float32(M[i, 0]) * u + np.float32(M[i, 1]) * v + np.float32(M[i, 2]) for i in range(3)]
    dx, dy, dz = (np.broadcast_to(a, (H, W)).astype(np.float32) for a in d)
    norm = np.sqrt(dx * dx + dy * dy + dz * dz)
    horizon, zenith = _bgr(app.sky_horizon_rgb), _bgr(app.sky_zenith_rgb)
    elev = np.arcsin(np.clip(dz / norm, -1.0, 1.0))
    t_sky = np.clip(elev / np.float32(math.radians(35.0)), 0.0, 1.0) ** np.float32(0.6)
    img = horizon + t_sky[..., None] * (zenith - horizon)

    def haze(colour: F32, dist_m: F32) -> F32:
        f = 1.0 - np.exp(-dist_m / np.float32(app.haze_m))
        out: F32 = colour + f[..., None] * (horizon - colour)
        return out

    ground = (dz < 0) & (C[2] > 0)
    s_g = np.where(ground, np.float32(-C[2]) / dz, np.float32(np.inf))
    y_g = np.where(ground, np.float32(C[1]) + s_g * dy, np.float32(np.inf))
    for ridge in sorted(scene.ridges, key=lambda r: -r.distance_m):
        _paint_ground(
            img, ground & (y_g > ridge.distance_m), dx, dy, dz, s_g, norm, C, M, app, tex, haze
        )
        ground &= y_g <= ridge.distance_m
        _paint_ridge(img, ridge, dx, dy, dz, norm, C, M, tex, haze)
    _paint_ground(img, ground, dx, dy, dz, s_g, norm, C, M, app, tex, haze)
    out: F32 = img.astype(np.float32)
    return out


def _paint_ground(
    img: F32,
    mask: NDArray[np.bool_],
    dx: F32,
    dy: F32,
    dz: F32,
    s_g: F32,
    norm: F32,
    C: Array,
    M: Array,
    app: Appearance,
    tex: _Textures,
    haze: Callable[[F32, F32], F32],
) -> None:
    """Paint the ground plane where `mask` holds (rows outside the mask are skipped)."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return
    sl = slice(int(rows[0]), int(rows[-1]) + 1)
    m = mask[sl]
    dx, dy, dz, s = dx[sl], dy[sl], dz[sl], np.where(m, s_g[sl], 0.0).astype(np.float32)
    x = np.float32(C[0]) + s * dx
    y = np.float32(C[1]) + s * dy
    # footprints from x = (C_x d_z - C_z d_x) / d_z, y likewise, all linear in (u, v)
    num_x = np.float32(C[0]) * dz - np.float32(C[2]) * dx
    num_y = np.float32(C[1]) * dz - np.float32(C[2]) * dy
    cx = C[0] * M[2, :2] - C[2] * M[0, :2]
    cy = C[1] * M[2, :2] - C[2] * M[1, :2]
    fp = _footprint(num_x, num_y, np.where(m, dz, np.float32(1.0)), cx, cy, M[2, :2], 1.0)
    big = np.float32(1e9)
    fp = _Footprint(*(np.where(m, a, big) for a in (fp.Jau, fp.Jav, fp.Jbu, fp.Jbv)))
    Fx, Fy = fp.extents()
    x, y = np.where(m, x, np.float32(0.0)), np.where(m, y, np.float32(0.0))
    fine = _iso_noise(tex.fine, x, y, fp)
    p0, p1, p2, p3 = _iso_layers(tex.patches, x, y, fp)  # two uncorrelated mixes of them:
    soil = np.clip((p0 + p1 + p2 + p3 - 0.5) / 1.2, 0.0, 1.0)  # patches of bare soil
    field = np.clip((0.85 * (p0 - p1 + p2 - p3) - 0.3) / 0.6, 0.0, 1.0)  # ploughed fields
    furrow = tex.furrows.lookup(x, Fx) * (0.6 + 0.4 * tex.furrow_mod.lookup(y, Fy))
    lum = np.clip(1.0 + 0.30 * fine + 0.16 * field * furrow, 0.35, 1.75)
    grass, soil_c = _bgr(app.grass_rgb), _bgr(app.soil_rgb)
    colour = (grass + soil[..., None] * (soil_c - grass)) * lum[..., None]
    colour = haze(colour.astype(np.float32), s * norm[sl])
    region = img[sl]
    region[m] = colour[m]


def _paint_ridge(
    img: F32,
    ridge: Ridge,
    dx: F32,
    dy: F32,
    dz: F32,
    norm: F32,
    C: Array,
    M: Array,
    tex: _Textures,
    haze: Callable[[F32, F32], F32],
) -> None:
    """Composite one ridge (vertical plane y = distance_m, base to crest) over `img`.

    Where the plane lies below z = 0 the ground in front hides it, so only the band between
    base and crest is painted.
    """
    k = float(ridge.distance_m - C[1])
    ahead = dy > 1e-6
    if k <= 0 or not ahead.any():
        return
    safe_dy = np.where(ahead, dy, np.float32(1.0))
    z_all = np.float32(C[2]) + np.float32(k) * dz / safe_dy
    band = ahead & (z_all > -1.0) & (z_all < ridge.crest_m + ridge.relief_m + 1.0)
    rows = np.flatnonzero(band.any(axis=1))
    if rows.size == 0:
        return
    sl = slice(int(rows[0]), int(rows[-1]) + 1)
    dx, dz, safe_dy, z, norm = dx[sl], dz[sl], safe_dy[sl], z_all[sl], norm[sl]
    s = _f32(np.float32(k) / safe_dy)
    x = _f32(np.float32(C[0]) + s * dx)
    fp = _footprint(dx, dz, safe_dy, M[0, :2], M[2, :2], M[1, :2], k)
    _, Fz = fp.extents()
    alpha = np.clip(0.5 + (_crest_m(ridge, x) - z) / np.maximum(Fz, 1e-6), 0.0, 1.0)
    alpha[~band[sl]] = 0.0
    big = np.float32(1e9)
    fp = _Footprint(
        *(np.where(alpha > 0, a, big) * np.float32(0.125) for a in (fp.Jau, fp.Jav, fp.Jbu, fp.Jbv))
    )
    eighth = np.float32(0.125)  # ridge texture: the ground's, eight times coarser
    lum = 1.0 + 0.35 * _iso_noise(tex.fine, _f32(x * eighth), _f32(z * eighth), fp)
    lum *= np.clip(0.8 + 0.2 * z / np.float32(max(ridge.crest_m, 1.0)), 0.8, 1.0)
    colour = haze(_f32(_bgr(ridge.color_rgb) * lum[..., None]), _f32(s * norm))
    img[sl] += alpha[..., None] * (colour - img[sl])


# --- objects -------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Poly:
    """A convex polygon to fill: pixel vertices (N, 2) and colour (BGR).

    With `face_from_px` (3x3: ideal pixel -> face-plane metres) the colour is mottled by a
    texture fixed to the face, so flat faces still have something to match.
    """

    uv: Array
    colour: F32
    face_from_px: Array | None = None


@dataclass(frozen=True)
class _Crown:
    """A tree crown: a shaded, leafy disc of pixel radius `radius_px` around `uv`."""

    uv: Array
    radius_px: float
    colour: F32
    sun_cam: Array
    seed: int


_Prim = _Poly | _Crown


class _Projector:
    """Ideal pinhole projection of one camera, with near-plane clipping of segments/polygons."""

    def __init__(self, cam: Camera) -> None:
        self.K, self.R, self.t = cam.K, cam.R, cam.t
        self.C = cam.center_gcs

    def cam(self, X_gcs: Array) -> Array:
        """Camera-frame coordinates (N, 3) of GCS points (N, 3)."""
        out: Array = np.atleast_2d(X_gcs) @ self.R.T + self.t
        return out

    def px(self, x_cam: Array) -> Array:
        """Ideal pixels (N, 2) of camera-frame points (N, 3) in front of the camera."""
        xn = x_cam[:, :2] / x_cam[:, 2:3]
        K = self.K
        return np.stack(
            [K[0, 0] * xn[:, 0] + K[0, 1] * xn[:, 1] + K[0, 2], K[1, 1] * xn[:, 1] + K[1, 2]],
            axis=1,
        )

    def depth(self, X_gcs: Array) -> float:
        """Distance (m) from the optical centre to a GCS point."""
        return float(np.linalg.norm(np.asarray(X_gcs) - self.C))

    def segment(self, A: Array, B: Array, radius_m: float, colour: F32) -> _Poly | None:
        """The image quad of a cylinder of radius_m around segment A-B (GCS), clipped."""
        a, b = self.cam(np.vstack([A, B]))
        if a[2] < NEAR_M and b[2] < NEAR_M:
            return None
        if a[2] < NEAR_M:
            a = a + (b - a) * (NEAR_M - a[2]) / (b[2] - a[2])
        elif b[2] < NEAR_M:
            b = b + (a - b) * (NEAR_M - b[2]) / (a[2] - b[2])
        pa, pb = self.px(np.vstack([a, b]))
        wa, wb = self.K[0, 0] * radius_m / a[2], self.K[0, 0] * radius_m / b[2]
        axis = pb - pa
        n = float(np.hypot(*axis))
        perp = np.array([-axis[1], axis[0]]) / n if n > 1e-9 else np.array([1.0, 0.0])
        return _Poly(
            np.array([pa + wa * perp, pb + wb * perp, pb - wb * perp, pa - wa * perp]), colour
        )

    def polygon(self, X_gcs: Array, colour: F32, textured: bool = False) -> _Poly | None:
        """The image polygon of a planar convex GCS polygon (N, 3), clipped at the near plane."""
        x = self.cam(X_gcs)
        face_from_px = None
        if textured:  # face axes: the first edge and its in-plane normal, metres from X[0]
            e1 = _unit(X_gcs[1] - X_gcs[0])
            n = np.cross(e1, X_gcs[2] - X_gcs[0])
            e2 = _unit(np.cross(_unit(n), e1))
            P = self.K @ np.column_stack([self.R @ e1, self.R @ e2, x[0]])
            if abs(np.linalg.det(P)) > 1e-12:
                face_from_px = np.linalg.inv(P)
        out = []
        for i in range(len(x)):
            p, q = x[i], x[(i + 1) % len(x)]
            if p[2] >= NEAR_M:
                out.append(p)
            if (p[2] >= NEAR_M) != (q[2] >= NEAR_M):
                out.append(p + (q - p) * (NEAR_M - p[2]) / (q[2] - p[2]))
        if len(out) < 3:
            return None
        return _Poly(self.px(np.array(out)), colour, face_from_px)


def _shade(colour: F32, normal: Array, sun: Array, ambient: float = 0.5) -> F32:
    """Lambert shading of a colour for a surface normal and a unit vector towards the sun."""
    out: F32 = colour * np.float32(ambient + (1.0 - ambient) * max(0.0, float(normal @ sun)))
    return out


_KIND_RGB = {
    "person": (44, 58, 104),
    "box": (156, 150, 140),
    "vehicle": (176, 48, 40),
    "tree": (58, 92, 44),
    "crane": (232, 188, 36),
}


def _cuboid(
    pj: _Projector,
    foot: Array,
    width: float,
    length: float,
    height: float,
    azimuth_deg: float,
    colour: F32,
    sun: Array,
) -> list[_Poly]:
    """Visible faces of an upright cuboid: base centre `foot`, `length` along the azimuth."""
    az = math.radians(azimuth_deg)
    along = np.array([math.sin(az), math.cos(az), 0.0]) * (length / 2.0)
    across = np.array([math.cos(az), -math.sin(az), 0.0]) * (width / 2.0)
    up = np.array([0.0, 0.0, height])
    half = up / 2.0
    faces: list[tuple[Array, Array, Array]] = []  # (outward normal, centre, corners)
    for n_vec, e in ((along, across), (-along, across), (across, along), (-across, along)):
        c = foot + n_vec + half
        quad = np.array([c + e - half, c - e - half, c - e + half, c + e + half])
        faces.append((_unit(n_vec), c, quad))
    t = foot + up
    top = np.array([t + along + across, t + along - across, t - along - across, t - along + across])
    faces.append((np.array([0.0, 0.0, 1.0]), t, top))
    polys = []
    for normal, centre, corners in faces:
        if float(normal @ (pj.C - centre)) <= 0:
            continue
        poly = pj.polygon(corners, _shade(colour, normal, sun), textured=True)
        if poly is not None:
            polys.append(poly)
    return polys


def _crane(pj: _Projector, ob: Obstacle, colour: F32, sun: Array) -> list[_Prim]:
    """A tower crane: lattice mast, jib and counter-jib, ballast, cab, trolley line and hook."""
    foot = np.asarray(ob.foot_gcs, dtype=np.float64)
    w = max(ob.width_m, 0.3)
    top = ob.height_m - w  # the jib's lower chords; its upper chord nearly reaches height_m
    jib = ob.jib_m if ob.jib_m > 0 else 0.9 * ob.height_m
    az = math.radians(ob.azimuth_deg)
    fwd = np.array([math.sin(az), math.cos(az), 0.0])
    side = np.array([math.cos(az), -math.sin(az), 0.0])
    z = np.array([0.0, 0.0, 1.0])
    r = max(0.04 * w, 0.03)
    dark = colour * np.float32(0.7)
    out: list[_Prim] = []

    def member(a: Array, b: Array, radius: float = r, c: F32 = dark) -> None:
        poly = pj.segment(a, b, radius, c)
        if poly is not None:
            out.append(poly)

    corners = [
        foot + (sx * side + sy * fwd) * (w / 2.0) for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))
    ]
    n_panels = max(1, round(top / w))
    for k in range(4):
        p, q = corners[k], corners[(k + 1) % 4]
        member(p, p + top * z, 1.3 * r, colour)
        for i in range(n_panels):
            z0, z1 = top * i / n_panels, top * (i + 1) / n_panels
            member(p + z1 * z, q + z1 * z)
            a, b = (p + z0 * z, q + z1 * z) if i % 2 == 0 else (q + z0 * z, p + z1 * z)
            member(a, b)
    head = foot + top * z
    apex = head + (ob.height_m - top) * z
    for c in corners:
        member(c + top * z, apex, r, colour)
    # jib (forward) and counter-jib (back): two lower chords and an upper chord
    for length, sign in ((jib, 1.0), (0.3 * jib, -1.0)):
        n_j = max(1, round(length / w))
        lo = [head + sx * side * (w / 2.0) for sx in (-1.0, 1.0)]
        hi = head + 0.8 * w * z
        end = sign * length * fwd
        for base in lo:
            member(base, base + end, 1.2 * r, colour)
        member(hi, hi + end * 0.98, 1.2 * r, colour)
        for i in range(n_j):
            f0, f1 = sign * length * i / n_j * fwd, sign * length * (i + 1) / n_j * fwd
            for base in lo:
                member(base + f0, hi + f1)
            member(lo[0] + f1, lo[1] + f1)
    # ties from the apex to the jib and counter-jib ends
    member(apex, head + 0.8 * w * z + 0.7 * jib * fwd, 0.6 * r)
    member(apex, head + 0.8 * w * z - 0.3 * jib * fwd, 0.6 * r)
    ballast = head - 0.3 * jib * 0.85 * fwd - 1.6 * z
    out.extend(_cuboid(pj, ballast, 1.4 * w, 2.0, 1.6, ob.azimuth_deg, _bgr((130, 130, 126)), sun))
    out.extend(
        _cuboid(
            pj,
            head + (w / 2 + 0.6) * side - 1.8 * z,
            1.2,
            1.6,
            1.6,
            ob.azimuth_deg,
            _bgr((210, 210, 200)),
            sun,
        )
    )
    trolley = head + 0.6 * jib * fwd
    hook = trolley - max(0.55 * top, 1.0) * z
    member(trolley, hook, 0.02, _bgr((40, 40, 40)))
    out.extend(_cuboid(pj, hook - 0.5 * z, 0.5, 0.5, 0.5, ob.azimuth_deg, dark, sun))
    return out


def _obstacle(pj: _Projector, ob: Obstacle, seq: int, sun: Array) -> list[_Prim]:
    """Primitives of one obstacle, by kind."""
    foot = np.asarray(ob.foot_gcs, dtype=np.float64)
    colour = _bgr(_KIND_RGB.get(ob.kind, _KIND_RGB["box"]))
    length = ob.length_m if ob.length_m > 0 else ob.width_m
    if ob.kind == "crane":
        return _crane(pj, ob, colour, sun)
    if ob.kind == "tree":
        radius = ob.width_m / 2.0
        centre = foot + np.array([0.0, 0.0, max(ob.height_m - radius, radius)])
        prims: list[_Prim] = []
        trunk = pj.segment(foot, centre, max(0.06 * ob.width_m, 0.08), _bgr((84, 64, 48)))
        if trunk is not None:
            prims.append(trunk)
        x = pj.cam(centre)[0]
        if x[2] > radius + NEAR_M:
            prims.append(
                _Crown(
                    pj.px(x[None])[0], float(pj.K[0, 0] * radius / x[2]), colour, pj.R @ sun, seq
                )
            )
        return prims
    if ob.kind == "person":
        body = _cuboid(pj, foot, ob.width_m, 0.3, ob.height_m - 0.24, ob.azimuth_deg, colour, sun)
        head = foot + np.array([0.0, 0.0, ob.height_m - 0.24])
        return [
            *body,
            *_cuboid(pj, head, 0.2, 0.2, 0.24, ob.azimuth_deg, _bgr((196, 160, 132)), sun),
        ]
    return list(_cuboid(pj, foot, ob.width_m, length, ob.height_m, ob.azimuth_deg, colour, sun))


def _poles(scene: Scene) -> Iterator[tuple[Array, float, list[Array]]]:
    """(foot GCS, pole height m, marker points GCS) of every calibration and check pole."""
    by_pole: dict[str, list[Array]] = {}
    for _, pole, X in pole_markers(scene):
        by_pole.setdefault(pole, []).append(X)
    z0 = scene.poles.ground_z_m
    for markers in by_pole.values():
        foot = np.array([markers[0][0], markers[0][1], z0])
        yield foot, max(float(m[2]) for m in markers) - z0, markers
    for cp in scene.check_poles:
        foot = np.asarray(cp.foot_gcs, dtype=np.float64)
        marks = [foot + np.array([0.0, 0.0, h]) for h in cp.marker_heights_m]
        yield foot, max(cp.marker_heights_m), marks


def _primitives(scene: Scene, cam: Camera) -> list[_Prim]:
    """Every object primitive of the scene for one camera, in painting order (far first)."""
    app = scene.appearance
    pj = _Projector(cam)
    sun_az, sun_el = math.radians(app.sun_azimuth_deg), math.radians(app.sun_elevation_deg)
    sun = np.array(
        [math.sin(sun_az) * math.cos(sun_el), math.cos(sun_az) * math.cos(sun_el), math.sin(sun_el)]
    )
    groups: list[tuple[float, list[_Prim]]] = []
    pole_c, marker_c = _bgr(app.pole_rgb), _bgr(app.marker_rgb)
    for foot, height, markers in _poles(scene):
        top = foot + np.array([0.0, 0.0, height + app.marker_band_m])
        prims: list[_Prim] = []
        body = pj.segment(foot, top, app.pole_radius_m, pole_c)
        if body is not None:
            prims.append(body)
        half = np.array([0.0, 0.0, app.marker_band_m / 2.0])
        for X in markers:
            band = pj.segment(X - half, X + half, app.marker_radius_m, marker_c)
            if band is not None:
                prims.append(band)
        groups.append((pj.depth((foot + top) / 2.0), prims))
    for seq, ob in enumerate(scene.obstacles):
        ref = np.asarray(ob.foot_gcs) + np.array([0.0, 0.0, ob.height_m / 2.0])
        groups.append((pj.depth(ref), _obstacle(pj, ob, seq, sun)))
    for spec in scene.conductors:
        cat = Catenary.from_sag(spec.name, spec.A_gcs, spec.B_gcs, spec.sag_m)
        X = cat.sample(max(2, math.ceil(cat.span_m / 2.0) + 1))
        colour = _bgr((64, 66, 72))
        for a, b in zip(X[:-1], X[1:], strict=True):
            seg = pj.segment(a, b, spec.diameter_m / 2.0, colour)
            if seg is not None:
                groups.append((pj.depth((a + b) / 2.0), [seg]))
    groups.sort(key=lambda g: -g[0])
    return [p for _, prims in groups for p in prims]


def _coverage(uv: Array, u0: int, v0: int, w: int, h: int, ss: int = 16) -> F32:
    """Area coverage (h, w) of a convex polygon over pixels [u0, u0 + w) x [v0, v0 + h).

    Exact along u (each sub-scanline's span is intersected with the pixel cells), midpoint
    sampled with `ss` sub-scanlines per pixel along v.
    """
    y = v0 - 0.5 + (np.arange(h * ss) + 0.5) / ss
    P, Q = uv, np.roll(uv, -1, axis=0)
    dy = Q[:, 1] - P[:, 1]
    keep = np.abs(dy) > 1e-12
    P, Q, dy = P[keep], Q[keep], dy[keep]
    lo, hi = np.minimum(P[:, 1], Q[:, 1]), np.maximum(P[:, 1], Q[:, 1])
    inside = (y[:, None] >= lo) & (y[:, None] < hi)
    x = P[:, 0] + (y[:, None] - P[:, 1]) * ((Q[:, 0] - P[:, 0]) / dy)
    xl = np.where(inside, x, np.inf).min(axis=1)
    xr = np.where(inside, x, -np.inf).max(axis=1)
    left = u0 - 0.5 + np.arange(w)
    cov = np.minimum(xr[:, None], left + 1.0) - np.maximum(xl[:, None], left)
    out: F32 = np.clip(cov, 0.0, 1.0).reshape(h, ss, w).mean(axis=1).astype(np.float32)
    return out


def _fill(img: F32, poly: _Poly, tile: F32 | None = None) -> None:
    """Composite a convex polygon over `img` with its pixel coverage as alpha."""
    H, W = img.shape[:2]
    lo = np.floor(poly.uv.min(axis=0) + 0.5).astype(int)
    hi = np.floor(poly.uv.max(axis=0) + 0.5).astype(int)
    u0, v0 = max(int(lo[0]), 0), max(int(lo[1]), 0)
    u1, v1 = min(int(hi[0]), W - 1), min(int(hi[1]), H - 1)
    if u1 < u0 or v1 < v0:
        return
    cover = _coverage(poly.uv, u0, v0, u1 - u0 + 1, v1 - v0 + 1)
    patch = img[v0 : v1 + 1, u0 : u1 + 1]
    colour: F32 = poly.colour
    if poly.face_from_px is not None and tile is not None:
        colour = _f32(
            poly.colour
            * (1.0 + 0.12 * _face_texture(poly.face_from_px, tile, u0, v0, cover.shape))[..., None]
        )
    patch += cover[..., None] * (colour - patch)


def _face_texture(face_from_px: Array, tile: F32, u0: int, v0: int, shape: tuple[int, ...]) -> F32:
    """Noise fixed to a face over a patch: cells of 0.12 m, or of two pixels when larger."""
    h, w = shape
    vv, uu = np.mgrid[v0 : v0 + h + 1, u0 : u0 + w + 1].astype(np.float64)
    q = np.stack([uu, vv, np.ones_like(uu)], axis=-1) @ face_from_px.T
    st = q[..., :2] / q[..., 2:3]
    step = max(float(np.abs(np.diff(st, axis=0)).max()), float(np.abs(np.diff(st, axis=1)).max()))
    cell = max(0.12, 2.0 * step)
    m = np.mod(st[:h, :w] / cell, tile.shape[0]).astype(np.float32)
    return _f32(cv2.remap(tile, m[..., 0], m[..., 1], cv2.INTER_LINEAR, None, cv2.BORDER_WRAP))


def _draw_crown(img: F32, crown: _Crown, leaves: F32) -> None:
    """Composite a shaded tree crown with a slightly irregular, anti-aliased outline."""
    H, W = img.shape[:2]
    r = crown.radius_px
    ext = 1.15 * r + 2.0
    u0, v0 = max(int(crown.uv[0] - ext), 0), max(int(crown.uv[1] - ext), 0)
    u1, v1 = min(int(crown.uv[0] + ext) + 1, W - 1), min(int(crown.uv[1] + ext) + 1, H - 1)
    if u1 < u0 or v1 < v0:
        return
    du = (np.arange(u0, u1 + 1, dtype=np.float32)[None, :] - np.float32(crown.uv[0])) / r
    dv = (np.arange(v0, v1 + 1, dtype=np.float32)[:, None] - np.float32(crown.uv[1])) / r
    du, dv = np.broadcast_arrays(du, dv)
    rho = np.hypot(du, dv)
    phi = np.arctan2(dv, du)
    rng = np.random.default_rng([crown.seed, 5])
    ph = rng.uniform(0, 2 * math.pi, 3)
    edge = 1.0 + 0.06 * (
        np.sin(3 * phi + ph[0]) + 0.7 * np.sin(5 * phi + ph[1]) + 0.5 * np.sin(11 * phi + ph[2])
    )
    alpha = np.clip((edge - rho) * np.float32(r) + 0.5, 0.0, 1.0)
    q = np.minimum(rho / edge, 1.0)
    nz = np.sqrt(np.maximum(1.0 - q * q, 0.0))
    s = crown.sun_cam
    lambert = np.clip(
        (du * s[0] + dv * s[1] - nz * s[2]) / np.maximum(np.hypot(rho, nz), 1e-6), 0.0, 1.0
    )
    cells = min(7.0, r / 3.0)
    off = rng.uniform(0, 256, 2)
    mx = np.mod(du * np.float32(cells) + np.float32(off[0]), 256).astype(np.float32)
    my = np.mod(dv * np.float32(cells) + np.float32(off[1]), 256).astype(np.float32)
    leaf = cv2.remap(leaves, mx, my, cv2.INTER_LINEAR, None, cv2.BORDER_WRAP)
    colour = crown.colour * ((0.35 + 0.65 * lambert) * (0.8 + 0.3 * leaf))[..., None]
    patch = img[v0 : v1 + 1, u0 : u1 + 1]
    patch += alpha[..., None] * (colour - patch)


def _camera_key(cam: Camera) -> bytes:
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

    def static_frame(self, camera: Camera, draft: bool = False) -> Image:
        """The noise-free frame (read-only, cached by pose) the camera sees."""
        key = _camera_key(camera)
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
        bg_key = _camera_key(ideal)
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
