"""The renderer: objects appear where project() puts them, the ground is textured, frames are
seeded, and the shipped scenes render at full size."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from towerwatch.geometry.camera import Camera, project, rays_gcs
from towerwatch.geometry.conductor import Catenary
from towerwatch.sim.observe import pole_markers, true_cameras
from towerwatch.sim.render import Renderer
from towerwatch.sim.render_objects import CRANE_PIECE_M, _crane, _Poly, _Projector
from towerwatch.sim.scene import Obstacle, Scene, load_scene

Image = NDArray[np.uint8]


@pytest.fixture(scope="module")
def demo() -> Scene:
    return load_scene("demo")


@pytest.fixture(scope="module")
def paper() -> Scene:
    # The paper's nine obstacle positions were separate shots; drawn at once, one stands in
    # front of pole P21's lowest marker, so marker checks use the scene without them.
    return dataclasses.replace(load_scene("paper"), obstacles=())


@pytest.fixture(scope="module")
def renderers(demo: Scene, paper: Scene) -> dict[str, Renderer]:
    """One renderer per scene for the module: variants made with `with_scene` share its
    ground, so each pose's ground is painted once."""
    return {"demo": Renderer(demo), "paper": Renderer(paper)}


@pytest.fixture(scope="module")
def demo_left(demo: Scene, renderers: dict[str, Renderer]) -> tuple[Renderer, Camera, Image]:
    renderer = renderers["demo"]
    cam = true_cameras(demo)[0]
    return renderer, cam, renderer.render(cam)


def _gray(img: Image) -> NDArray[np.float64]:
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float64)


def _isolated_markers(scene: Scene, cam: Camera, clear_px: float = 9.0) -> list[int]:
    """Indices of markers no other pole comes within clear_px of in the image."""
    markers = pole_markers(scene)
    X = np.array([m[2] for m in markers])
    uv = project(cam, X)
    feet = {m[1]: np.array([m[2][0], m[2][1], scene.poles.ground_z_m]) for m in markers}
    top = max(scene.poles.marker_heights_m) + 0.2
    keep = []
    for i, (_, pole, _) in enumerate(markers):
        near = False
        for other, foot in feet.items():
            if other == pole:
                continue
            a, b = project(cam, np.vstack([foot, foot + [0.0, 0.0, top]]))
            t = np.clip(np.dot(uv[i] - a, b - a) / np.dot(b - a, b - a), 0.0, 1.0)
            near |= bool(np.linalg.norm(uv[i] - (a + t * (b - a))) < clear_px)
        if not near and np.all((uv[i] > 10) & (uv[i] < np.array(scene.image_size) - 10)):
            keep.append(i)
    return keep


def _blob_centroid(
    gray: NDArray[np.float64], uv: NDArray[np.float64], threshold: float, radius: int = 7
) -> NDArray[np.float64] | None:
    """Centroid of the thresholded white blob nearest uv, weighted by brightness above it."""
    u0, v0 = round(uv[0]), round(uv[1])
    win = gray[v0 - radius : v0 + radius + 1, u0 - radius : u0 + radius + 1]
    n, labels = cv2.connectedComponents((win > threshold).astype(np.uint8))
    if n < 2:
        return None
    label = (
        labels[radius, radius]
        if labels[radius, radius]
        else np.bincount(labels.ravel())[1:].argmax() + 1
    )
    w = np.where(labels == label, win - threshold, 0.0)
    vv, uu = np.mgrid[v0 - radius : v0 + radius + 1, u0 - radius : u0 + radius + 1]
    return np.array([(w * uu).sum() / w.sum(), (w * vv).sum() / w.sum()])


@pytest.mark.parametrize("name", ["demo", "paper"])
@pytest.mark.parametrize("distortion", [False, True])
def test_white_markers_are_centred_where_project_puts_them(
    name: str, distortion: bool, demo: Scene, paper: Scene, renderers: dict[str, Renderer]
) -> None:
    scene = demo if name == "demo" else paper
    renderer = renderers[name]
    X = np.array([m[2] for m in pole_markers(scene)])
    for cam in true_cameras(scene, distortion):
        gray = _gray(renderer.render(cam))
        keep = _isolated_markers(scene, cam)
        assert len(keep) >= 0.6 * len(X)
        uv = project(cam, X)
        errors = []
        for i in keep:
            c = _blob_centroid(gray, uv[i], threshold=205.0)
            assert c is not None, f"no white blob at marker {i}"
            errors.append(float(np.linalg.norm(c - uv[i])))
        assert max(errors) < 0.5, (name, distortion, max(errors))
        assert float(np.median(errors)) < 0.15


def test_marker_pixels_sit_exactly_on_the_projection(
    demo: Scene, renderers: dict[str, Renderer]
) -> None:
    """The image difference a marker makes is centred on its projection to a few 0.01 px."""
    renderer = renderers["demo"]
    # painting the markers in the pole's colour leaves everything else as it was
    grey = dataclasses.replace(demo.appearance, marker_rgb=demo.appearance.pole_rgb)
    plain = renderer.with_scene(dataclasses.replace(demo, appearance=grey))
    X = np.array([m[2] for m in pole_markers(demo)])
    for cam in true_cameras(demo, distortion=True):
        diff = np.abs(_gray(renderer.render(cam)) - _gray(plain.render(cam)))
        uv = project(cam, X)
        errors = []
        for i in _isolated_markers(demo, cam):
            u0, v0 = round(uv[i, 0]), round(uv[i, 1])
            w = diff[v0 - 7 : v0 + 8, u0 - 7 : u0 + 8]
            vv, uu = np.mgrid[v0 - 7 : v0 + 8, u0 - 7 : u0 + 8]
            c = np.array([(w * uu).sum(), (w * vv).sum()]) / w.sum()
            errors.append(float(np.linalg.norm(c - uv[i])))
        assert max(errors) < 0.06 and float(np.median(errors)) < 0.03, errors


def _ground_windows(scene: Scene, cam: Camera, win: int) -> list[tuple[int, int]]:
    """Top-left corners of windows whose four corners all see the ground or a ridge's face."""
    W, H = scene.image_size
    near_ridge = min((r.distance_m for r in scene.ridges), default=math.inf)
    out = []
    for v in range(0, H - win, win):
        for u in range(0, W - win, win):
            corners = np.array(
                [[u, v], [u + win - 1, v], [u, v + win - 1], [u + win - 1, v + win - 1]]
            )
            d = rays_gcs(cam, corners)
            C = cam.center_gcs
            with np.errstate(divide="ignore"):
                s_ground = np.where(d[:, 2] < 0, -C[2] / d[:, 2], np.inf)
                s_ridge = np.where(d[:, 1] > 0, (near_ridge - C[1]) / d[:, 1], np.inf)
            below_crest = (
                C[2] + s_ridge * d[:, 2] < scene.ridges[0].crest_m - scene.ridges[0].relief_m
                if scene.ridges
                else False
            )
            if np.all(np.isfinite(s_ground) | below_crest):
                out.append((u, v))
    return out


def test_ground_is_textured_everywhere_below_the_horizon(
    demo: Scene, renderers: dict[str, Renderer]
) -> None:
    """Every 24 px window of bare ground or ridge has texture; objects are left out here
    because a box face is flat on purpose."""
    bare = dataclasses.replace(demo, obstacles=(), conductors=())
    cam = true_cameras(bare)[0]
    gray = _gray(renderers["demo"].with_scene(bare).render(cam))
    windows = _ground_windows(bare, cam, 24)
    assert len(windows) > 2000  # most of the picture is ground
    stds = np.array([gray[v : v + 24, u : u + 24].std() for u, v in windows])
    worst = windows[int(stds.argmin())]
    assert stds.min() > 2.5, f"flat ground: std {stds.min():.2f} in the window at {worst}"
    assert np.median(stds) > 8.0


def test_ground_texture_is_fine_near_the_poles(demo_left: tuple[Renderer, Camera, Image]) -> None:
    """Near the poles the ground has detail across as well as along the view (for stereo)."""
    _, cam, img = demo_left
    gray = _gray(img)
    u, v = (round(c) for c in project(cam, [[2.0, 90.0, 0.0]])[0])
    patch = gray[v - 40 : v + 40, u - 100 : u + 100]
    gu = np.abs(np.diff(patch, axis=1)).mean()
    gv = np.abs(np.diff(patch, axis=0)).mean()
    assert gu > 2.0 and gv > 2.0, (gu, gv)


def test_sky_is_plain_above_the_ridges(demo_left: tuple[Renderer, Camera, Image]) -> None:
    _, _, img = demo_left
    top = img[:20, 1700:1900].astype(np.float64)  # no conductor, crane or ridge up there
    assert top.std(axis=(0, 1)).max() < 1.5
    b, g, r = top.mean(axis=(0, 1))
    assert b > r  # bluish


def test_frames_are_seeded(demo_left: tuple[Renderer, Camera, Image], demo: Scene) -> None:
    renderer, cam, clean = demo_left
    a = renderer.render(cam, np.random.default_rng(7))
    b = renderer.render(cam, np.random.default_rng(7))
    c = renderer.render(cam, np.random.default_rng(8))
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert np.array_equal(renderer.render(cam), clean)  # no rng: no noise
    noise = a.astype(np.float64) - clean
    unclipped = (clean > 10) & (clean < 245)
    assert noise[unclipped].std() == pytest.approx(demo.appearance.noise_sigma, rel=0.1)
    assert abs(noise[unclipped].mean()) < 0.05
    # a fresh renderer of the same scene paints the same static frame
    assert np.array_equal(Renderer(demo).render(cam), clean)


def test_texture_seed_changes_the_ground(
    demo: Scene, demo_left: tuple[Renderer, Camera, Image]
) -> None:
    _, cam, clean = demo_left
    other = dataclasses.replace(demo, appearance=dataclasses.replace(demo.appearance, seed=99))
    img = Renderer(other).render(cam)
    assert np.abs(img.astype(np.int16) - clean)[600:].mean() > 10


@pytest.mark.parametrize("name", ["demo", "paper"])
def test_shipped_scenes_render_at_full_size(name: str, renderers: dict[str, Renderer]) -> None:
    scene = load_scene(name)
    renderer = renderers[name].with_scene(scene)
    for cam in true_cameras(scene, distortion=True):
        img = renderer.render(cam, np.random.default_rng(0))
        assert img.shape == (scene.image_size[1], scene.image_size[0], 3)
        assert img.dtype == np.uint8
        assert 40 < img.mean() < 200 and img.std() > 15


def test_draft_frames_are_quick_sketches_of_the_same_view(
    demo_left: tuple[Renderer, Camera, Image],
) -> None:
    renderer, cam, clean = demo_left
    draft = renderer.render(cam, draft=True)
    assert draft.shape == clean.shape
    small = (160, 90)
    a = cv2.resize(draft, small, interpolation=cv2.INTER_AREA).astype(np.float64)
    b = cv2.resize(clean, small, interpolation=cv2.INTER_AREA).astype(np.float64)
    assert np.abs(a - b).mean() < 6.0


def test_conductors_hang_where_their_catenaries_project(
    demo: Scene, demo_left: tuple[Renderer, Camera, Image]
) -> None:
    """What the conductors add to the picture lies on their projected catenaries, and all of
    each visible catenary shows."""
    renderer, cam, img = demo_left
    bare = renderer.with_scene(dataclasses.replace(demo, conductors=())).render(cam)
    diff = np.abs(_gray(img) - _gray(bare))
    W, H = demo.image_size
    on_line = np.zeros((H, W), dtype=np.uint8)
    visible = 0
    for spec in demo.conductors:
        cat = Catenary.from_sag(spec.name, spec.A_gcs, spec.B_gcs, spec.sag_m)
        X = cat.sample(2000)
        X = X[(X[:, 1] - cam.center_gcs[1]) > 20.0]  # in front of the camera
        uv = project(cam, X)
        inside = np.all((uv >= 2) & (uv < np.array([W, H]) - 2), axis=1)
        for u, v in uv[inside]:
            visible += 1
            assert diff[round(v) - 1 : round(v) + 2, round(u) - 1 : round(u) + 2].max() > 5.0
        pts = np.round(np.clip(uv, -30000, 30000)).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(on_line, [pts], False, 1, thickness=7)
    assert visible > 500
    assert diff[on_line == 0].max() < 1.0  # nothing drawn off the catenaries


def test_a_crane_driven_in_changes_only_where_it_stands(
    demo: Scene, demo_left: tuple[Renderer, Camera, Image]
) -> None:
    renderer, cam, before = demo_left
    crane = next(o for o in demo.obstacles if o.kind == "crane")
    moved = dataclasses.replace(crane, foot_gcs=(-14.0, 250.0, 0.0))
    others = tuple(o for o in demo.obstacles if o.name != crane.name)
    after = renderer.with_scene(dataclasses.replace(demo, obstacles=(*others, moved))).render(cam)
    changed = np.abs(after.astype(np.int16) - before).max(axis=2) > 20
    vs, us = np.nonzero(changed)
    # every changed pixel lies near the old or the new crane's projected outline
    pts = []
    for ob in (crane, moved):
        foot = np.array(ob.foot_gcs)
        reach = ob.jib_m + 2.0
        for dx in (-reach, reach):
            for dy in (-reach, reach):
                for z in (0.0, ob.height_m + 1.0):
                    pts.append(foot + [dx, dy, z])
    uv = project(cam, np.array(pts))
    half = len(uv) // 2
    inside = np.zeros(len(us), dtype=bool)
    for box in (uv[:half], uv[half:]):
        lo, hi = box.min(axis=0) - 3, box.max(axis=0) + 3
        inside |= (us >= lo[0]) & (us <= hi[0]) & (vs >= lo[1]) & (vs <= hi[1])
    assert changed.sum() > 2000 and inside.all()


def test_every_obstacle_kind_renders(
    demo: Scene, demo_left: tuple[Renderer, Camera, Image]
) -> None:
    renderer, cam, before = demo_left
    for kind in ("person", "box", "vehicle", "tree", "crane", "unknown-kind"):
        ob = Obstacle("X", (3.0, 120.0, 0.0), 5.0, kind=kind, width_m=2.0, jib_m=6.0)
        img = renderer.with_scene(dataclasses.replace(demo, obstacles=(ob,))).render(cam)
        u, v = project(cam, [[3.0, 120.0, 2.0]])[0]
        assert (
            np.abs(img.astype(np.int16) - before)[
                round(v) - 5 : round(v) + 5, round(u) - 3 : round(u) + 3
            ].max()
            > 20
        ), kind


def test_demo_scene_is_a_span_seen_from_the_tower(demo: Scene) -> None:
    left, right = true_cameras(demo)
    assert np.linalg.norm(left.center_gcs - right.center_gcs) == pytest.approx(2.0)
    X = np.array([m[2] for m in pole_markers(demo)])
    for cam in (left, right):
        uv = project(cam, X)
        assert np.all((uv > 0) & (uv < np.array(demo.image_size)))
    assert len(demo.conductors) == 3 and len(demo.ridges) >= 1
    assert {o.kind for o in demo.obstacles} >= {"tree", "crane", "box"}
    crane = next(o for o in demo.obstacles if o.kind == "crane")
    az = math.radians(crane.azimuth_deg)
    tip = np.array(crane.foot_gcs[:2]) + crane.jib_m * np.array([math.sin(az), math.cos(az)])
    phases_x = [c.A_gcs[0] for c in demo.conductors]
    # base and jib tip lie outside the corridor (12 m beyond the outer phases)
    assert min(abs(crane.foot_gcs[0]), abs(tip[0])) > max(abs(x) for x in phases_x) + 12.0


def test_a_crane_is_painted_far_to_near_in_short_pieces(demo: Scene) -> None:
    """A front member hides the members behind it: painted in list order, a jib chord 3 m
    behind a mast member was painted over it (and the matcher measured the chord)."""
    cam = true_cameras(demo)[0]
    crane = next(o for o in demo.obstacles if o.kind == "crane")
    crane = dataclasses.replace(crane, foot_gcs=(-24.0, 250.0, 0.0))
    sun = np.array([0.0, 0.6, 0.8])
    prims = _crane(_Projector(cam), crane, np.array([90, 90, 200], np.float32), sun)
    pieces = [p for p in prims if isinstance(p, _Poly) and math.isfinite(p.depth_m)]
    assert len(pieces) > 200  # a lattice of many members, each cut in pieces
    depths = np.array([p.depth_m for p in pieces])
    # far first; overlaps with the neighbours shift a midpoint by up to a radius (0.08 m)
    assert np.all(np.diff(depths) <= 0.1), np.diff(depths).max()
    # no piece longer than CRANE_PIECE_M plus its two overlaps (pixels back to metres)
    f = float(cam.K[0, 0])
    axis_px = np.array([np.linalg.norm(p.uv[1] - p.uv[0]) for p in pieces])
    assert float(np.max(axis_px * depths / f)) <= CRANE_PIECE_M + 0.25
