"""The background of a rendered frame: seeded ground texture, distant ridges and the sky.

The ground plane z = 0 is painted per pixel from its ray-ground intersection with seeded
multi-scale noise, each scale faded out where the pixel's footprint on the ground is too large
to show it, so the texture neither aliases nor shimmers under small rotations (registration
relies on that); distant ridges are vertical planes with a smooth crest; the sky is a gradient
in elevation.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from towerwatch.geometry.camera import Camera
from towerwatch.sim.render_common import F32, Array, _bgr, _f32
from towerwatch.sim.scene import Appearance, Ridge, Scene

_TILE = 512  # side of a periodic 2-D noise tile, cells
_TABLE = 16384  # length of a periodic 1-D noise table, samples (remap needs < 32767)
_TABLE_LEVELS = 14  # blurred copies of a 1-D table, sigma 0.5 * (2**l - 1) samples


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
