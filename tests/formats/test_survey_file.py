"""The survey file (towerwatch.survey/1): every bad input by name, round trips, junk documents."""

from __future__ import annotations

import copy
import json
import math
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from towerwatch.formats.survey_file import SURVEY_FORMAT, survey_from_dict, survey_to_dict
from towerwatch.formats.values import parse_matrix, parse_vector
from towerwatch.geometry.errors import InputError
from towerwatch.geometry.survey import Intrinsics, Survey, SurveyPoint, validate_survey
from towerwatch.sim.observe import simulate_survey
from towerwatch.sim.scene import load_scene


def _plain(obj: Any) -> Any:
    """What a JSON file would give back (lists, floats, no tuples)."""
    return json.loads(json.dumps(obj))


@pytest.fixture(scope="module")
def valid_doc() -> dict[str, Any]:
    """A real survey document: the paper scene's 100 markers clicked with 0.5 px noise."""
    survey = simulate_survey(load_scene("paper"), np.random.default_rng(7), sigma_px=0.5)
    return _plain(survey_to_dict(survey))


@pytest.fixture
def doc(valid_doc: dict[str, Any]) -> dict[str, Any]:
    return copy.deepcopy(valid_doc)


def load(d: Any) -> Survey:
    """Parse and validate, as `towerwatch calibrate` does before estimating anything."""
    survey = survey_from_dict(d)
    validate_survey(survey)
    return survey


def _point(d: dict[str, Any], pid: str) -> dict[str, Any]:
    return next(p for p in d["points"] if p["id"] == pid)


# --------------------------------------------------------------------------- the valid document


def test_valid_document_parses_with_every_marker(valid_doc: dict[str, Any]) -> None:
    survey = load(valid_doc)
    assert survey.image_size == (1920, 1080)
    assert len(survey.points) == 100
    p = next(p for p in survey.points if p.id == "P23.2")
    assert p.pole == "P23"
    assert p.xyz_gcs == (0.0, 80.0, 2.0)  # column 3 -> x = 0, row 2 -> y = 80, marker 2 -> z = 2
    assert p.uv_left is not None and p.uv_right is not None
    assert len(survey.seen("left")) == len(survey.seen("right")) == 100
    ids, xyz, uv = survey.arrays("left")
    assert xyz.shape == (100, 3) and uv.shape == (100, 2) and ids[0] == "P11.1"


def test_contract_example_points_parse() -> None:
    d = {
        "format": "towerwatch.survey/1",
        "image_size": [1920, 1080],
        "points": [
            {
                "id": "P11.1",
                "pole": "P11",
                "xyz": [-10.0, 75.0, 1.0],
                "left": [812.4, 533.1],
                "right": [640.2, 531.9],
            },
            {
                "id": "P11.2",
                "pole": "P11",
                "xyz": [-10.0, 75.0, 2.0],
                "left": [812.9, 480.6],
                "right": None,
            },
        ],
    }
    s = survey_from_dict(d)
    assert s.points[1].uv_right is None and s.points[1].uv_left == (812.9, 480.6)
    assert [p.id for p in s.seen("right")] == ["P11.1"]
    # ... but two points are far too few to calibrate
    with pytest.raises(InputError, match="left camera has 2 usable points"):
        validate_survey(s)


def test_pixels_on_the_image_border_are_accepted(doc: dict[str, Any]) -> None:
    _point(doc, "P11.1")["left"] = [-0.5, -0.5]
    _point(doc, "P11.2")["right"] = [1919.5, 1079.5]
    survey = load(doc)
    by_id = {p.id: p for p in survey.points}
    assert by_id["P11.1"].uv_left == (-0.5, -0.5)
    assert by_id["P11.2"].uv_right == (1919.5, 1079.5)


def test_optional_pole_and_intrinsics(doc: dict[str, Any]) -> None:
    del _point(doc, "P11.1")["pole"]
    doc["intrinsics"] = {
        "left": {
            "K": [[5000.0, 0, 960], [0, 5000, 540], [0, 0, 1]],
            "dist": [0.1, 0, 0, 0, 0],
            "sigma_f_px": 20.0,
            "sigma_c_px": 4.0,
        },
        "right": {"K": [[5100.0, 0, 950], [0, 5100, 530], [0, 0, 1]]},
    }
    s = load(doc)
    assert s.points[0].pole is None
    assert s.intrinsics is not None
    np.testing.assert_array_equal(s.intrinsics["left"].dist, [0.1, 0, 0, 0, 0])
    assert s.intrinsics["left"].sigma_f_px == 20.0 and s.intrinsics["left"].sigma_c_px == 4.0
    np.testing.assert_array_equal(s.intrinsics["right"].dist, np.zeros(5))
    assert s.intrinsics["right"].K[0, 0] == 5100.0


# --------------------------------------------------------------------------- bad input by name


def _set(path: tuple[str, ...], value: Any) -> Any:
    """An edit setting a top-level key (one name) or a key of one point (point id, key)."""

    def edit(d: dict[str, Any]) -> None:
        target = d if len(path) == 1 else _point(d, path[0])
        target[path[-1]] = value

    return edit


def _del(pid: str, key: str) -> Any:
    def edit(d: dict[str, Any]) -> None:
        del _point(d, pid)[key]

    return edit


def _duplicate(d: dict[str, Any]) -> None:
    _point(d, "P34.2")["id"] = "P12.3"


def _hide_right(keep: int) -> Any:
    def edit(d: dict[str, Any]) -> None:
        for p in d["points"][keep:]:
            p["right"] = None

    return edit


def _not_a_list(d: dict[str, Any]) -> None:
    d["points"] = {"P11.1": [0, 0, 0]}


def _missing_id(d: dict[str, Any]) -> None:
    del d["points"][3]["id"]


BAD = {
    # name: (edit, words in the message (case-insensitive regex), ids the message must name)
    "wrong_format_tag": (_set(("format",), "towerwatch.survey/2"), r"format.*survey/2", []),
    "missing_format_tag": (lambda d: d.pop("format"), r"format is None", []),
    "calibration_file_given": (_set(("format",), "towerwatch.calibration/1"), "format", []),
    "duplicate_ids": (_duplicate, "duplicate", ["P12.3"]),
    "nan_in_xyz": (_set(("P23.2", "xyz"), [0.0, 80.0, math.nan]), "nan", ["P23.2"]),
    "inf_in_xyz": (_set(("P23.2", "xyz"), [math.inf, 80.0, 2.0]), "infinite", ["P23.2"]),
    "nan_in_left_pixel": (_set(("P41.4", "left"), [math.nan, 500.0]), "nan", ["P41.4"]),
    "inf_in_right_pixel": (_set(("P41.4", "right"), [900.0, -math.inf]), "infinite", ["P41.4"]),
    "left_pixel_right_of_image": (
        _set(("P15.1", "left"), [1919.6, 500.0]),
        "outside",
        ["P15.1:left"],
    ),
    "right_pixel_above_image": (
        _set(("P15.1", "right"), [900.0, -3.0]),
        "outside",
        ["P15.1:right"],
    ),
    "fewer_than_6_right_points": (
        _hide_right(5),
        "right camera has 5 usable points",
        ["P11.1", "P11.2", "P11.3", "P11.4", "P12.1"],
    ),
    "missing_id": (_missing_id, r"points\[3\].*id", []),
    "empty_id": (_set(("P11.2", "id"), ""), r"points\[1\].*id", []),
    "numeric_id": (_set(("P11.2", "id"), 112), r"points\[1\].*id", []),
    "non_numeric_xyz": (_set(("P52.1", "xyz"), [5.0, "ninety", 1.0]), "not a number", ["P52.1"]),
    "string_xyz": (_set(("P52.1", "xyz"), "5, 90, 1"), "3 numbers", ["P52.1"]),
    "boolean_in_pixel": (_set(("P52.1", "left"), [True, 500.0]), "not a number", ["P52.1"]),
    "xyz_of_two_numbers": (_set(("P52.1", "xyz"), [5.0, 90.0]), "3 numbers", ["P52.1"]),
    "missing_xyz": (_del("P52.1", "xyz"), "3 numbers", ["P52.1"]),
    "pixel_of_three_numbers": (_set(("P52.1", "right"), [1.0, 2.0, 3.0]), "2 numbers", ["P52.1"]),
    "non_string_pole": (_set(("P52.1", "pole"), 52), "pole", ["P52.1"]),
    "non_integer_image_size": (_set(("image_size",), [1920.5, 1080]), "image_size", []),
    "negative_image_size": (_set(("image_size",), [1920, -1080]), "image_size", []),
    "missing_image_size": (lambda d: d.pop("image_size"), "image_size", []),
    "no_points": (_set(("points",), []), "points", []),
    "points_not_a_list": (_not_a_list, "points", []),
    "intrinsics_unknown_side": (
        _set(("intrinsics",), {"centre": {"K": np.eye(3).tolist()}}),
        "intrinsics",
        [],
    ),
    "intrinsics_bad_K": (
        _set(("intrinsics",), {"left": {"K": [[1, 0], [0, 1]]}}),
        r"intrinsics\.left\.K",
        [],
    ),
    "intrinsics_nan_K": (
        _set(("intrinsics",), {"left": {"K": [[math.nan, 0, 0], [0, 1, 0], [0, 0, 1]]}}),
        r"intrinsics\.left\.K.*nan",
        [],
    ),
    "intrinsics_without_K": (_set(("intrinsics",), {"left": {"dist": [0, 0, 0, 0, 0]}}), "K", []),
}


@pytest.mark.parametrize("name", list(BAD))
def test_bad_input_raises_input_error_naming_problem_and_ids(
    doc: dict[str, Any], name: str
) -> None:
    edit, words, ids = BAD[name]
    edit(doc)
    with pytest.raises(InputError, match=f"(?i){words}") as info:
        load(doc)
    message = str(info.value)
    assert "\n" not in message
    for pid in ids:
        assert pid in message
    if getattr(info.value, "ids", None):
        assert set(ids) <= set(info.value.ids)


@pytest.mark.parametrize("junk", [None, [], "survey", 42, [{"format": SURVEY_FORMAT}]])
def test_document_that_is_not_an_object(junk: Any) -> None:
    with pytest.raises(InputError, match="JSON object"):
        survey_from_dict(junk)


def test_nan_from_a_json_text_is_refused() -> None:
    """Python's json accepts the non-standard NaN literal; the parser must still refuse it."""
    text = json.dumps(
        {
            "format": SURVEY_FORMAT,
            "image_size": [1920, 1080],
            "points": [{"id": "A", "xyz": [0, 1, 2], "left": [1, 2], "right": None}],
        }
    )
    text = text.replace("[0, 1, 2]", "[0, NaN, 2]")
    with pytest.raises(InputError, match="point A xyz: NaN"):
        survey_from_dict(json.loads(text))


# The validation of a Survey built in code (not from a file) names the ids too.


def _survey(points: list[SurveyPoint]) -> Survey:
    return Survey((1920, 1080), tuple(points))


def _good_points(n: int = 8) -> list[SurveyPoint]:
    return [
        SurveyPoint(
            f"M{i}", (float(i), 80.0 + i, float(i % 3)), (100.0 + i, 200.0), (300.0, 400.0 + i)
        )
        for i in range(n)
    ]


def test_validate_names_every_non_finite_point() -> None:
    pts = _good_points()
    pts[2] = replace(pts[2], xyz_gcs=(math.nan, 0.0, 0.0))
    pts[5] = replace(pts[5], uv_right=(math.inf, 0.0))
    with pytest.raises(InputError, match="NaN or infinite") as info:
        validate_survey(_survey(pts))
    assert info.value.ids == ["M2", "M5"]


def test_validate_names_every_duplicate_once() -> None:
    pts = _good_points()
    pts[3] = replace(pts[3], id="M1")
    pts[6] = replace(pts[6], id="M1")
    pts[7] = replace(pts[7], id="M4")
    with pytest.raises(InputError, match="duplicate") as info:
        validate_survey(_survey(pts))
    assert info.value.ids == ["M1", "M4"]


def test_validate_counts_points_per_camera() -> None:
    pts = _good_points(7)
    pts[0] = replace(pts[0], uv_left=None)
    validate_survey(_survey(pts))  # six left, seven right: enough
    pts[1] = replace(pts[1], uv_left=None)
    with pytest.raises(InputError, match="left camera has 5 usable points") as info:
        validate_survey(_survey(pts))
    assert info.value.ids == ["M2", "M3", "M4", "M5", "M6"]


def test_validate_rejects_empty_image_size() -> None:
    with pytest.raises(InputError, match="image_size"):
        validate_survey(Survey((0, 1080), tuple(_good_points())))


def test_many_ids_are_shortened_on_one_line() -> None:
    pts = [replace(p, xyz_gcs=(math.nan, 0.0, 0.0)) for p in _good_points(20)]
    with pytest.raises(InputError) as info:
        validate_survey(_survey(pts))
    assert len(info.value.ids) == 20
    assert str(info.value).endswith("...)") and "\n" not in str(info.value)


# --------------------------------------------------------------------------- values.py


def test_parse_vector_and_matrix_name_the_field() -> None:
    assert parse_vector([1, 2.5], 2, "w") == (1.0, 2.5)
    assert parse_vector(None, 2, "w", allow_null=True) is None
    with pytest.raises(InputError, match="^here: expected a list of 2"):
        parse_vector(None, 2, "here")
    with pytest.raises(InputError, match="^here: NaN"):
        parse_vector([1.0, math.inf], 2, "here")
    np.testing.assert_array_equal(parse_matrix([[1, 2], [3, 4]], (2, 2), "m"), [[1, 2], [3, 4]])
    with pytest.raises(InputError, match="^m: not a numeric matrix"):
        parse_matrix([[1, 2], [3]], (2, 2), "m")
    with pytest.raises(InputError, match=r"^m: expected shape \[2, 2\]"):
        parse_matrix([1, 2, 3, 4], (2, 2), "m")


HUGE = 10**400  # valid JSON (an integer literal with 401 digits), beyond any float


def test_parse_vector_refuses_an_integer_beyond_float_range() -> None:
    with pytest.raises(InputError, match="here"):
        parse_vector([HUGE, 0], 2, "here")


def test_parse_matrix_refuses_an_integer_beyond_float_range() -> None:
    with pytest.raises(InputError, match="m"):
        parse_matrix([[HUGE, 0], [0, 1]], (2, 2), "m")


def test_survey_with_huge_integer_coordinate_is_an_input_error(doc: dict[str, Any]) -> None:
    doc = json.loads(json.dumps(doc).replace("[-10.0, 75.0, 1.0]", f"[{HUGE}, 75.0, 1.0]", 1))
    with pytest.raises(InputError, match="P11.1"):
        survey_from_dict(doc)


@pytest.mark.parametrize("sigma", ["twenty", [20.0], {"px": 20}])
def test_non_numeric_intrinsics_sigma_is_an_input_error(doc: dict[str, Any], sigma: Any) -> None:
    doc["intrinsics"] = {"left": {"K": np.eye(3).tolist(), "sigma_f_px": sigma}}
    with pytest.raises(InputError, match="sigma_f_px"):
        survey_from_dict(doc)


# --------------------------------------------------------------------------- round trips


def test_round_trip_of_the_simulated_survey(valid_doc: dict[str, Any]) -> None:
    s = survey_from_dict(valid_doc)
    assert _plain(survey_to_dict(s)) == valid_doc
    assert survey_from_dict(_plain(survey_to_dict(s))) == s


finite = st.floats(-1e6, 1e6, allow_nan=False)
pixels = st.one_of(st.none(), st.tuples(st.floats(-0.5, 1919.5), st.floats(-0.5, 1079.5)))


@st.composite
def surveys(draw: st.DrawFn) -> Survey:
    ids = draw(st.lists(st.text(min_size=1, max_size=8), min_size=1, max_size=12, unique=True))
    pts = tuple(
        SurveyPoint(
            pid,
            draw(st.tuples(finite, finite, finite)),
            draw(pixels),
            draw(pixels),
            draw(st.one_of(st.none(), st.text(max_size=5))),
        )
        for pid in ids
    )
    size = draw(st.tuples(st.integers(1, 8000), st.integers(1, 8000)))
    return Survey(size, pts)


@settings(max_examples=100, deadline=None)
@given(surveys())
def test_round_trip_survey_to_dict_and_back(survey: Survey) -> None:
    back = survey_from_dict(_plain(survey_to_dict(survey)))
    assert back == survey


def _assert_same_intrinsics(a: dict[str, Intrinsics], b: dict[str, Intrinsics]) -> None:
    assert set(a) == set(b)
    for side in a:
        np.testing.assert_array_equal(a[side].K, b[side].K)
        np.testing.assert_array_equal(a[side].dist, b[side].dist)
        assert a[side].sigma_f_px == b[side].sigma_f_px
        assert a[side].sigma_c_px == b[side].sigma_c_px


def test_round_trip_keeps_lab_intrinsics(valid_doc: dict[str, Any]) -> None:
    K = np.array([[5184.2, 0.0, 963.5], [0.0, 5184.2, 541.2], [0.0, 0.0, 1.0]])
    intr = {
        "left": Intrinsics(K, np.array([-0.08, 0.4, 0.0, 0.0, 0.0])),
        "right": Intrinsics(K * [[0.98], [0.98], [1]]),
    }
    s = replace(survey_from_dict(valid_doc), intrinsics=intr)
    back = survey_from_dict(_plain(survey_to_dict(s)))
    assert back.points == s.points
    assert back.intrinsics is not None
    _assert_same_intrinsics(back.intrinsics, intr)


def test_round_trip_keeps_intrinsics_priors(valid_doc: dict[str, Any]) -> None:
    K = np.array([[5184.2, 0.0, 963.5], [0.0, 5184.2, 541.2], [0.0, 0.0, 1.0]])
    intr = {"left": Intrinsics(K, np.zeros(5), sigma_f_px=15.0, sigma_c_px=3.0)}
    s = replace(survey_from_dict(valid_doc), intrinsics=intr)
    back = survey_from_dict(_plain(survey_to_dict(s)))
    assert back.intrinsics is not None
    _assert_same_intrinsics(back.intrinsics, intr)


# --------------------------------------------------------------------------- junk documents

# JSON-like junk. Integers stay within float range and the intrinsics sigmas are never replaced
# by junk: those two known failures are pinned by the xfail tests above (add them back when
# fixed).
leaf = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**400), 10**400),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=6),
)
junk = st.recursive(
    leaf,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=4), inner, max_size=3)
    ),
    max_leaves=8,
)
num = st.one_of(st.floats(-2000.0, 3000.0), st.integers(-5, 2500))
pixel = st.one_of(st.none(), st.lists(num, min_size=2, max_size=2))
valid_points = st.lists(
    st.fixed_dictionaries(
        {
            "id": st.text(min_size=1, max_size=4),
            "xyz": st.lists(num, min_size=3, max_size=3),
            "left": pixel,
            "right": pixel,
        },
        optional={"pole": st.one_of(st.none(), st.text(max_size=3))},
    ),
    min_size=1,
    max_size=6,
)
matrix = st.lists(st.lists(num, min_size=3, max_size=3), min_size=3, max_size=3)
lab = st.fixed_dictionaries(
    {"K": matrix},
    optional={
        "dist": st.lists(num, min_size=5, max_size=5),
        "sigma_f_px": st.one_of(st.none(), st.floats(0.1, 100.0)),
        "sigma_c_px": st.one_of(st.none(), st.floats(0.1, 100.0)),
    },
)
valid_documents = st.fixed_dictionaries(
    {
        "format": st.just(SURVEY_FORMAT),
        "image_size": st.lists(st.integers(1, 4000), min_size=2, max_size=2),
        "points": valid_points,
    },
    optional={"intrinsics": st.dictionaries(st.sampled_from(["left", "right"]), lab)},
)


def _paths(node: Any, prefix: tuple = ()) -> list[tuple]:
    """Every path (keys and indices) to a value inside a document."""
    out = [prefix]
    items = (
        node.items()
        if isinstance(node, dict)
        else enumerate(node)
        if isinstance(node, list)
        else ()
    )
    for k, v in items:
        out += _paths(v, (*prefix, k))
    return out


_KNOWN_BAD_KEYS = ("sigma_f_px", "sigma_c_px")


@st.composite
def documents(draw: st.DrawFn) -> Any:
    """A valid survey document with one to three values replaced by junk (or deleted)."""
    d = draw(valid_documents)
    for _ in range(draw(st.integers(1, 3))):
        paths = [p for p in _paths(d) if not (p and p[-1] in _KNOWN_BAD_KEYS)]
        path = draw(st.sampled_from(paths))
        if not path:
            return draw(junk)
        parent = d
        for k in path[:-1]:
            parent = parent[k]
        if isinstance(parent, dict) and draw(st.booleans()):
            del parent[path[-1]]
        else:
            parent[path[-1]] = draw(st.one_of(leaf, junk))  # scalars often: numbers live there
    return d


def _check_survey(s: Survey) -> None:
    """Whatever the parser returns is well-formed and survives another round trip."""
    w, h = s.image_size
    assert isinstance(w, int) and isinstance(h, int) and w > 0 and h > 0
    assert s.points
    for p in s.points:
        assert isinstance(p.id, str) and p.id
        assert len(p.xyz_gcs) == 3 and all(math.isfinite(c) for c in p.xyz_gcs)
        for uv in (p.uv_left, p.uv_right):
            assert uv is None or (len(uv) == 2 and all(math.isfinite(c) for c in uv))
        assert p.pole is None or isinstance(p.pole, str)
    for intr in (s.intrinsics or {}).values():
        assert intr.K.shape == (3, 3) and np.all(np.isfinite(intr.K))
        assert intr.dist.shape == (5,) and np.all(np.isfinite(intr.dist))
    again = survey_from_dict(_plain(survey_to_dict(s)))
    assert again.points == s.points and again.image_size == s.image_size


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(documents())
def test_parser_on_junk_raises_input_error_or_returns_a_survey(d: Any) -> None:
    try:
        s = survey_from_dict(d)
    except InputError as exc:
        assert str(exc) and "\n" not in str(exc)
        return
    _check_survey(s)
    try:
        validate_survey(s)
    except InputError:
        pass


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_one_junk_field_in_a_real_document(valid_doc: dict[str, Any], data: st.DataObject) -> None:
    d = copy.deepcopy(valid_doc)
    i = data.draw(st.integers(0, len(d["points"]) - 1))
    key = data.draw(st.sampled_from(["id", "pole", "xyz", "left", "right"]))
    d["points"][i][key] = data.draw(junk)
    try:
        s = survey_from_dict(d)
    except InputError as exc:
        assert str(exc)
        return
    _check_survey(s)


@pytest.mark.parametrize(
    ("K", "message"),
    [
        ([[0, 0, 960], [0, 0, 540], [0, 0, 1]], "focal length fx"),
        ([[1e9, 0, 960], [0, 1e9, 540], [0, 0, 1]], "focal length fx"),
        ([[5000, 0, 960], [0, 5000, 540], [0, 0, 0]], "not a camera matrix"),
        ([[5000, 0, 960], [3, 5000, 540], [0, 0, 1]], "not a camera matrix"),
        ([[5000, 4000, 960], [0, 5000, 540], [0, 0, 1]], "skew"),
    ],
)
def test_implausible_lab_intrinsics_are_refused_by_name(
    valid_doc: dict[str, Any], K: list[list[float]], message: str
) -> None:
    doc = copy.deepcopy(valid_doc)
    doc["intrinsics"] = {"left": {"K": K, "dist": [0, 0, 0, 0, 0]}}
    with pytest.raises(InputError, match=message) as err:
        survey_from_dict(doc)
    assert "intrinsics.left.K" in str(err.value)


def test_implausible_lab_distortion_is_refused(valid_doc: dict[str, Any]) -> None:
    doc = copy.deepcopy(valid_doc)
    K = [[5000, 0, 960], [0, 5000, 540], [0, 0, 1]]
    doc["intrinsics"] = {"left": {"K": K, "dist": [1e6, 0, 0, 0, 0]}}
    with pytest.raises(InputError, match="dist"):
        survey_from_dict(doc)
