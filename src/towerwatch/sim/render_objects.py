"""The objects of a rendered frame: poles and markers, obstacles (boxes, people, vehicles,
trees, cranes) and conductors, as convex polygons and tree crowns painted far to near.

Polygons are composited with their pixel coverage (exact across, 16 sub-scanlines down); box
faces carry a texture fixed to the face; tree crowns are shaded, leafy discs.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import numpy as np

from towerwatch.geometry.camera import Camera
from towerwatch.geometry.conductor import Catenary
from towerwatch.sim.observe import pole_markers
from towerwatch.sim.render_common import F32, NEAR_M, Array, _bgr, _f32, _unit
from towerwatch.sim.scene import Obstacle, Scene

CRANE_PIECE_M = 1.0  # longest piece of a crane member painted at one depth (m)


@dataclass(frozen=True)
class _Poly:
    """A convex polygon to fill: pixel vertices (N, 2) and colour (BGR).

    With `face_from_px` (3x3: ideal pixel -> face-plane metres) the colour is mottled by a
    texture fixed to the face, so flat faces still have something to match.
    """

    uv: Array
    colour: F32
    face_from_px: Array | None = None
    depth_m: float = math.nan  # a segment's: its midpoint's distance from the camera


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
            np.array([pa + wa * perp, pb + wb * perp, pb - wb * perp, pa - wa * perp]),
            colour,
            depth_m=self.depth((A + B) / 2.0),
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
    """A tower crane: lattice mast, jib and counter-jib, ballast, cab, trolley line and hook.

    Painted far to near piece by piece, so a front member hides the ones behind it (in the
    order they were listed a jib chord 3 m behind a mast member was painted over it).
    """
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
    parts: list[tuple[float, list[_Prim]]] = []  # (depth, primitives), painted far to near

    def member(a: Array, b: Array, radius: float = r, c: F32 = dark) -> None:
        # pieces of at most CRANE_PIECE_M, each at its own depth: a lattice's members cross
        # one another, and one long member (a jib chord) has no single depth to sort it by
        n = max(1, math.ceil(float(np.linalg.norm(b - a)) / CRANE_PIECE_M))
        e = (b - a) / n
        lap = _unit(e) * radius  # pieces overlap by a radius: no seam where they meet
        for i in range(n):
            p, q = a + i * e, a + (i + 1) * e
            poly = pj.segment(p - lap if i else p, q + lap if i < n - 1 else q, radius, c)
            if poly is not None:
                parts.append((pj.depth((p + q) / 2.0), [poly]))

    def solid(polys: list[_Poly], centre: Array) -> None:
        parts.append((pj.depth(centre), list(polys)))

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
    grey = _bgr((130, 130, 126))
    solid(_cuboid(pj, ballast, 1.4 * w, 2.0, 1.6, ob.azimuth_deg, grey, sun), ballast + 0.8 * z)
    cab = head + (w / 2 + 0.6) * side - 1.8 * z
    white = _bgr((210, 210, 200))
    solid(_cuboid(pj, cab, 1.2, 1.6, 1.6, ob.azimuth_deg, white, sun), cab + 0.8 * z)
    trolley = head + 0.6 * jib * fwd
    hook = trolley - max(0.55 * top, 1.0) * z
    member(trolley, hook, 0.02, _bgr((40, 40, 40)))
    solid(_cuboid(pj, hook - 0.5 * z, 0.5, 0.5, 0.5, ob.azimuth_deg, dark, sun), hook - 0.25 * z)
    parts.sort(key=lambda g: -g[0])
    return [prim for _, prims in parts for prim in prims]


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
