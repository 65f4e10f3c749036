"""Alarm rules: severities at the thresholds, uncertainty, trust, fingerprints, device faults."""

from __future__ import annotations

import math
from dataclasses import replace
from datetime import UTC, datetime

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from towerwatch.config.models import OBJECT_CLASSES, ThresholdsConfig, default_threshold_tree
from towerwatch.geometry.conductor import Catenary, Clearance, clearance_to
from towerwatch.monitoring.rules import (
    Decision,
    DeviceFault,
    Footprint,
    MeasuredObject,
    Refusal,
    RuleParams,
    assign_fingerprint,
    conservative_severity,
    decide_object,
    device_decisions,
    evaluate_cycle,
    resolved_device_codes,
)
from towerwatch.storage.alarms import ClearanceObservation, clearance_fingerprint

RANK = {None: -1, "notice": 0, "warning": 1, "critical": 2}
LEVELS = ("critical", "warning", "notice")
EPS = 0.01
FAR = 50.0  # a clearance component that triggers nothing
EXACT = RuleParams(k_sigma=0.0)


@pytest.fixture(scope="module")
def t220() -> ThresholdsConfig:
    return ThresholdsConfig(**default_threshold_tree(220))


def clr(
    distance: float = FAR,
    vertical: float = FAR,
    horizontal: float = FAR,
    sd: float = 0.0,
    sv: float = 0.0,
    sh: float = 0.0,
) -> Clearance:
    return Clearance("B", distance, vertical, horizontal, np.zeros(3), sd, sv, sh)


def obj(
    clearance: Clearance,
    xy: tuple[float, float] = (5.0, 5.0),
    kind: str = "crane",
    cov: object = None,
    height: float = 10.0,
) -> MeasuredObject:
    cov_gcs = np.diag([0.04, 0.04, 0.04]) if cov is None else cov
    return MeasuredObject(kind, (xy[0], xy[1], height), cov_gcs, clearance, height)  # type: ignore[arg-type]


# ---------------------------------------------------------------- severities at the thresholds


def test_tree_220kv_table_values(t220: ThresholdsConfig) -> None:
    """Hard numbers of the 220 kV tree row: critical < 4.0 m 3-D, warning < 6.0, notice < 15."""
    sev = [conservative_severity(t220, "tree", clr(distance=d), EXACT) for d in (3.99, 4.0, 5.99)]
    assert sev == ["critical", "warning", "warning"]
    assert conservative_severity(t220, "tree", clr(distance=6.0), EXACT) == "notice"
    assert conservative_severity(t220, "tree", clr(distance=14.99), EXACT) == "notice"
    assert conservative_severity(t220, "tree", clr(distance=15.0), EXACT) is None
    under = [clr(vertical=v, horizontal=0.0) for v in (4.49, 4.5, 6.49, 6.5)]
    assert [conservative_severity(t220, "tree", c, EXACT) for c in under] == [
        "critical",
        "warning",
        "warning",
        "notice",
    ]


def _limits(t: ThresholdsConfig, kind: str, attr: str) -> dict[str, float]:
    ct = t.for_class(kind)
    return {name: getattr(getattr(ct, name), attr) for name in LEVELS}


@pytest.mark.parametrize("kv", [110, 220, 330, 500])
@pytest.mark.parametrize("kind", OBJECT_CLASSES)
@pytest.mark.parametrize("component", ["distance", "vertical"])
def test_severity_at_and_around_each_threshold(kv: int, kind: str, component: str) -> None:
    t = ThresholdsConfig(**default_threshold_tree(kv))
    attr = "clearance_3d_m" if component == "distance" else "vertical_m"
    limits = _limits(t, kind, attr)

    def sev(value: float) -> str | None:
        c = clr(distance=value) if component == "distance" else clr(vertical=value, horizontal=0)
        return conservative_severity(t, kind, c, EXACT)

    for level in LEVELS:
        lim = limits[level]
        assert sev(lim - EPS) is not None and RANK[sev(lim - EPS)] >= RANK[level], (level, lim)
        at, above = sev(lim), sev(lim + EPS)
        assert RANK[at] < RANK[level], f"{level}: exactly at {lim} m must not be {level}"
        assert RANK[above] < RANK[level]
    assert sev(limits["critical"] - EPS) == "critical"
    assert sev(limits["notice"]) is None
    assert sev(limits["notice"] + 1.0) is None


def test_vertical_limits_apply_only_under_the_conductor(t220: ThresholdsConfig) -> None:
    beside = clr(distance=FAR, vertical=3.0, horizontal=10.0)
    under = clr(distance=FAR, vertical=3.0, horizontal=1.0)
    assert conservative_severity(t220, "tree", under, EXACT) == "critical"
    assert conservative_severity(t220, "tree", beside, EXACT) is None


def test_point_above_the_conductor_is_critical(t220: ThresholdsConfig) -> None:
    c = clr(distance=FAR, vertical=-2.0, horizontal=0.5)
    assert conservative_severity(t220, "crane", c, EXACT) == "critical"


def test_unknown_class_uses_other(t220: ThresholdsConfig) -> None:
    c = clr(distance=7.0)  # above the crane/building 3-D critical... other takes the largest
    assert conservative_severity(t220, "kite", c, EXACT) == conservative_severity(
        t220, "other", c, EXACT
    )


# ---------------------------------------------------------------- uncertainty


def test_uncertainty_makes_the_decision_more_conservative(t220: ThresholdsConfig) -> None:
    exact = clr(distance=4.2)
    noisy = clr(distance=4.2, sd=0.3)
    assert conservative_severity(t220, "tree", exact) == "warning"
    assert conservative_severity(t220, "tree", noisy) == "critical"  # 4.2 - 1 * 0.3 < 4.0
    assert conservative_severity(t220, "tree", noisy, EXACT) == "warning"
    assert conservative_severity(t220, "tree", clr(distance=4.2, sd=0.1)) == "warning"
    assert conservative_severity(t220, "tree", noisy, RuleParams(k_sigma=0.5)) == "warning"


def test_horizontal_sigma_pulls_a_point_into_the_corridor(t220: ThresholdsConfig) -> None:
    c = clr(vertical=3.0, horizontal=3.4, sh=0.5)  # 3.4 - 0.5 <= 3.0 m corridor
    assert conservative_severity(t220, "tree", c) == "critical"
    assert conservative_severity(t220, "tree", c, EXACT) is None


def test_decision_records_measured_and_conservative_values(t220: ThresholdsConfig) -> None:
    """Crane at 220 kV: critical below 6.0 m; 6.1 m measured, sigma 0.2 m -> 5.9 m -> critical."""
    m = obj(clr(distance=6.1, vertical=FAR, horizontal=0.0, sd=0.2))
    d = decide_object("v", m, t220)
    assert isinstance(d, Decision)
    assert d.clearance_m == 6.1  # the stored value is the measured one
    assert d.conservative_clearance_m == pytest.approx(5.9)
    assert d.sigma_clearance_m == 0.2
    assert d.severity == "critical"
    assert decide_object("v", m, t220, None, EXACT).severity == "warning"  # type: ignore[union-attr]


@settings(max_examples=300, deadline=None)
@given(
    kind=st.sampled_from(OBJECT_CLASSES),
    distance=st.floats(-5.0, 40.0),
    vertical=st.floats(-5.0, 40.0),
    horizontal=st.floats(0.0, 20.0),
    delta=st.floats(0.0, 10.0),
    sigma=st.floats(0.0, 1.0),
)
def test_severity_is_monotone_in_clearance(
    kind: str, distance: float, vertical: float, horizontal: float, delta: float, sigma: float
) -> None:
    t = ThresholdsConfig(**default_threshold_tree(220))

    def rank(d: float, v: float, h: float, s: float) -> int:
        return RANK[conservative_severity(t, kind, clr(d, v, h, s, s, s))]

    base = rank(distance, vertical, horizontal, sigma)
    assert rank(distance + delta, vertical, horizontal, sigma) <= base
    assert rank(distance, vertical + delta, horizontal, sigma) <= base
    assert rank(distance, vertical, horizontal + delta, sigma) <= base
    assert rank(distance, vertical, horizontal, min(sigma + delta, 5.0)) >= base


# ---------------------------------------------------------------- trust


def test_large_sigma_is_refused_with_a_reason(t220: ThresholdsConfig) -> None:
    bad = obj(clr(distance=0.5, sd=1.5))  # would be critical, but is not measurable
    verdict = decide_object("v", bad, t220)
    assert isinstance(verdict, Refusal)
    assert verdict.reason == "sigma_too_large"
    assert "1.50 m" in verdict.detail
    result = evaluate_cycle("v", [bad], t220)
    assert result.alarming == () and result.decisions == ()
    assert [r.reason for r in result.refusals] == ["sigma_too_large"]
    assert result.observations(datetime.now(UTC)) == []
    assert verdict.fingerprint in result.fingerprints_seen  # held: not counted as clear


def test_sigma_at_the_limit_is_still_trusted(t220: ThresholdsConfig) -> None:
    assert isinstance(decide_object("v", obj(clr(distance=0.5, sd=1.0)), t220), Decision)
    strict = RuleParams(max_sigma_m=0.5)
    assert isinstance(
        decide_object("v", obj(clr(distance=0.5, sd=0.6)), t220, None, strict), Refusal
    )


def test_a_large_sigma_that_cannot_change_the_verdict_is_a_trusted_clear(
    t220: ThresholdsConfig,
) -> None:
    """The far counter-jib: 22 m from every conductor with a clearance sigma of 1.4 m. Within
    3 sigma it stays over every limit (the bounds say 17.5 m at worst), so it is clear, and
    counts as clear where an alarm was open."""
    far = obj(clr(distance=22.0, sd=1.4, sh=1.4), xy=(-20.0, 280.0))
    bounds = (
        Clearance("A", 17.5, 30.0, 17.0, np.zeros(3)),
        Clearance("B", 20.0, 32.0, 19.0, np.zeros(3)),
    )
    trusted = replace(far, clearance_bounds=bounds)
    assert isinstance(decide_object("v", far, t220), Refusal)  # no bounds: refused as before
    verdict = decide_object("v", trusted, t220)
    assert isinstance(verdict, Decision) and verdict.severity is None
    known = {clearance_fingerprint("v", -20.0, 280.0): (-20.0, 280.0)}
    result = evaluate_cycle("v", [trusted], t220, known=known)
    assert result.refusals == () and result.alarming == ()
    assert result.fingerprints_seen == frozenset()  # clear: the open alarm counts towards resolving


def test_a_large_sigma_whose_bounds_reach_a_limit_is_refused(t220: ThresholdsConfig) -> None:
    """One conductor's bound inside the notice distance (15 m for a crane at 220 kV) is enough:
    the sigma could change the verdict, so the point cannot be measured."""
    bounds = (
        Clearance("A", 17.5, 30.0, 17.0, np.zeros(3)),
        Clearance("C", 12.0, 30.0, 11.0, np.zeros(3)),
    )
    near = obj(clr(distance=22.0, sd=3.3), xy=(-20.0, 280.0))
    verdict = decide_object("v", replace(near, clearance_bounds=bounds), t220)
    assert isinstance(verdict, Refusal) and verdict.reason == "sigma_too_large"
    assert "within 3 sigma" in verdict.detail and "12.0 m from conductor C" in verdict.detail
    nan_bound = (Clearance("A", math.nan, 30.0, 17.0, np.zeros(3)),)
    assert isinstance(decide_object("v", replace(near, clearance_bounds=nan_bound), t220), Refusal)


@pytest.mark.parametrize(
    ("measured", "reason"),
    [
        (obj(clr(distance=math.nan)), "non_finite"),
        (obj(clr(), xy=(math.inf, 0.0)), "non_finite"),
        (obj(clr(), cov=np.ones((2, 2))), "bad_covariance"),
        (obj(clr(), cov=np.diag([0.01, -1.0, 0.01])), "bad_covariance"),
        (obj(clr(), cov=np.array([[1, 0.5, 0], [0, 1, 0], [0, 0, 1.0]])), "bad_covariance"),
        (obj(clr(distance=1.0), height=-3.0), "below_ground"),
    ],
)
def test_malformed_measurements_are_refused(
    t220: ThresholdsConfig, measured: MeasuredObject, reason: str
) -> None:
    verdict = decide_object("v", measured, t220)
    assert isinstance(verdict, Refusal)
    assert verdict.reason == reason
    assert verdict.detail


# ---------------------------------------------------------------- fingerprints


@pytest.mark.parametrize("noise_m", [0.1, 0.2, 0.3])
def test_fingerprint_stable_under_noise_near_a_cell_border(noise_m: float) -> None:
    rng = np.random.default_rng(1234)
    truth = np.array([3.95, 10.02])  # 5 cm and 2 cm from the borders of 2 m cells
    first = truth + rng.normal(0.0, noise_m, 2)
    fp0 = assign_fingerprint("span12", *first)
    known = {fp0: (float(first[0]), float(first[1]))}  # the open alarm after cycle 1
    jittered = truth + rng.normal(0.0, noise_m, (200, 2))
    fps = {assign_fingerprint("span12", x, y, known) for x, y in jittered}
    assert fps == {fp0}
    raw = {clearance_fingerprint("span12", x, y) for x, y in jittered}
    assert len(raw) > 1  # without hysteresis the same object would split into several alarms


def test_fingerprint_stable_inside_a_cell_without_history() -> None:
    rng = np.random.default_rng(7)
    pts = np.array([5.0, -3.0]) + rng.uniform(-0.3, 0.3, (100, 2))
    assert {assign_fingerprint("v", x, y) for x, y in pts} == {"v:clearance:2:-2"}


@pytest.mark.parametrize("cells_apart", [2, 3, 5])
def test_fingerprints_distinct_for_objects_cells_apart(cells_apart: int) -> None:
    a = (5.0, 5.0)
    b = (5.0 + 2.0 * cells_apart, 5.0)
    fa = assign_fingerprint("v", *a)
    assert assign_fingerprint("v", *b, known={fa: a}) != fa
    c = (5.0, 5.0 - 2.0 * cells_apart)
    assert len({fa, assign_fingerprint("v", *b), assign_fingerprint("v", *c)}) == 3


def test_fingerprint_carries_the_view() -> None:
    assert assign_fingerprint("a", 1.0, 1.0) != assign_fingerprint("b", 1.0, 1.0)
    known = {"a:clearance:0:0": (1.0, 1.0)}
    assert assign_fingerprint("a", 1.1, 1.1, known) == "a:clearance:0:0"


def test_one_object_seen_twice_in_a_cycle_gives_one_decision(t220: ThresholdsConfig) -> None:
    near = obj(clr(distance=4.5), xy=(5.0, 5.0))
    nearer = obj(clr(distance=3.0), xy=(5.2, 5.1))
    for order in ([near, nearer], [nearer, near]):
        result = evaluate_cycle("v", order, t220)
        assert len(result.decisions) == 1
        assert result.decisions[0].severity == "critical"
        assert result.decisions[0].clearance_m == 3.0


def test_points_across_a_cell_border_in_one_cycle_share_a_fingerprint(
    t220: ThresholdsConfig,
) -> None:
    # 1.9 and 2.1 m lie in different 2 m cells; without history they would open two alarms.
    a = obj(clr(distance=4.5), xy=(1.9, 5.0))
    b = obj(clr(distance=3.0), xy=(2.1, 5.0))
    result = evaluate_cycle("v", [a, b], t220)
    assert len(result.decisions) == 1
    assert result.decisions[0].clearance_m == 3.0
    far = obj(clr(distance=3.0), xy=(9.0, 5.0))
    assert len(evaluate_cycle("v", [a, far], t220).decisions) == 2


def test_points_of_one_group_share_one_decision_however_far_apart(t220: ThresholdsConfig) -> None:
    # A crane: its hook and its jib tip lie metres apart but are one object.
    hook = replace(obj(clr(distance=9.0), xy=(-12.0, 258.0)), group="baseline:0")
    jib = replace(obj(clr(distance=3.0), xy=(-6.0, 250.0)), group="baseline:0")
    other = replace(obj(clr(distance=5.0), xy=(-6.5, 250.5)), group="baseline:1")
    result = evaluate_cycle("v", [hook, jib], t220)
    assert len(result.decisions) == 1
    assert result.decisions[0].clearance_m == 3.0
    # The worst point's cell: the alarm stores that point, so it snaps back next cycle.
    assert result.decisions[0].fingerprint == clearance_fingerprint("v", -6.0, 250.0)
    assert len(evaluate_cycle("v", [hook, other], t220).decisions) == 2
    # A member near an open alarm keeps the group on that alarm, whatever the order.
    known = {"v:clearance:-6:129": (-12.3, 258.2)}
    for order in ([hook, jib], [jib, hook]):
        (decision,) = evaluate_cycle("v", order, t220, known=known).decisions
        assert decision.fingerprint == "v:clearance:-6:129" and decision.clearance_m == 3.0


def test_a_refused_point_of_a_group_holds_the_group_fingerprint(t220: ThresholdsConfig) -> None:
    good = replace(obj(clr(distance=3.0), xy=(0.5, 0.5)), group="g")
    shaky = replace(obj(clr(distance=3.0, sd=5.0), xy=(20.0, 20.0)), group="g")
    result = evaluate_cycle("v", [good, shaky], t220)
    assert [r.fingerprint for r in result.refusals] == [result.decisions[0].fingerprint]


def test_a_group_stays_on_its_open_alarm_when_only_a_refused_member_is_near_it(
    t220: ThresholdsConfig,
) -> None:
    # Cycle 1 stored the jib tip; in cycle 2 the tip's measurement is refused and the group's
    # other point lies metres away. The group is still that alarm's object: it must refresh
    # the alarm, not open a second one beside it.
    known = {"v:clearance:-3:125": (-6.0, 250.0)}
    tip = replace(obj(clr(distance=3.0, sd=5.0), xy=(-6.2, 250.1)), group="g")
    mast = replace(obj(clr(distance=6.0), xy=(-12.0, 258.0)), group="g")
    for order in ([tip, mast], [mast, tip]):
        result = evaluate_cycle("v", order, t220, known=known)
        (decision,) = result.decisions
        assert decision.fingerprint == "v:clearance:-3:125" and decision.clearance_m == 6.0
        assert [r.fingerprint for r in result.refusals] == ["v:clearance:-3:125"]


def test_a_far_point_scattering_in_depth_keeps_its_open_alarm(t220: ThresholdsConfig) -> None:
    # Measured by the soak (seed 5): a crane jib tip ~280 m out, seen at the same pixel every
    # cycle, its GCS y scattering with sigma_y 6.5 m. The open alarm had kept y = 281.68; a
    # later cycle saw the tip at y = 279.52, 2.2 m off, beyond the fixed 1.5 m snap radius.
    known = {"span1:clearance:-2:140": (-3.343, 281.683)}
    cov = np.diag([0.082, 6.486, 0.176]) ** 2
    tip = obj(clr(distance=3.9), xy=(-3.325, 279.516), cov=cov, height=20.12)
    (decision,) = evaluate_cycle("span1", [tip], t220, known=known).alarming
    assert decision.fingerprint == "span1:clearance:-2:140"
    # The same offset across the line of sight (x, sigma 0.08 m) is another object.
    beside = obj(clr(distance=3.9), xy=(-1.143, 281.683), cov=cov, height=20.12)
    (other,) = evaluate_cycle("span1", [beside], t220, known=known).alarming
    assert other.fingerprint != "span1:clearance:-2:140"
    # And a huge sigma snaps no farther than snap_max_m.
    vague = obj(clr(distance=3.9), xy=(-3.343, 251.0), cov=np.diag([0.01, 1e4, 0.01]))
    (alone,) = evaluate_cycle("span1", [vague], t220, known=known).alarming
    assert alone.fingerprint != "span1:clearance:-2:140"
    # Without a usable covariance the fixed radius alone applies.
    assert assign_fingerprint("span1", -3.325, 279.516, known, cov_xy_m2=[[1.0]]) != (
        "span1:clearance:-2:140"
    )


def test_an_alarm_keeps_its_object_where_it_measured_it_before(t220: ThresholdsConfig) -> None:
    # Measured by the soak (seed 2026): a crane's hook block opened an alarm (notice); the
    # next cycle its jib tip, 11 m away, was measured too and the alarm moved there
    # (critical); the cycle after, only the hook measured, 22 sigma_x off the stored tip.
    cov_hook = np.diag([0.364, 7.268, 0.2]) ** 2
    cov_tip = np.diag([0.120, 6.797, 0.1]) ** 2

    def hook(y: float) -> MeasuredObject:
        return replace(obj(clr(distance=10.25), (-12.786, y), cov=cov_hook, height=9.1), group="g")

    tip = replace(obj(clr(distance=3.62), (-4.547, 263.301), cov=cov_tip, height=20.5), group="g")
    first = evaluate_cycle("span1", [hook(255.969)], t220)
    (fp,) = [d.fingerprint for d in first.alarming]
    z_hook = float(hook(255.969).X_gcs[2])
    assert first.footprints == {fp: Footprint(((-12.786, 255.969),), (), (z_hook,))}
    known = {fp: (-12.786, 255.969)}
    second = evaluate_cycle("span1", [hook(256.2), tip], t220, known=known, footprints={})
    (worst,) = second.alarming
    assert worst.fingerprint == fp and worst.severity == "critical"
    footprint = {fp: first.footprints[fp].extended(second.footprints[fp], 64, 8)}
    assert len(footprint[fp].points_xy) == 3  # both points of the group, one decision stored
    assert footprint[fp].points_gcs[-1] == (-4.547, 263.301, float(tip.X_gcs[2]))
    assert Footprint(((0.0, 1.0),)).extended(second.footprints[fp], 64, 8).points_gcs == (
        (0.0, 1.0),  # heights unknown for one point: the footprint gives (x, y)
        (-12.786, 256.2),
        (-4.547, 263.301),
    )
    assert first.footprints[fp].extended(second.footprints[fp], 2, 8).points_xy == (
        (-12.786, 256.2),
        (-4.547, 263.301),
    )
    known = {fp: (-4.547, 263.301)}  # the stored point moved to the tip
    third = [hook(256.103)]
    (alone,) = evaluate_cycle("span1", third, t220, known=known).alarming
    assert alone.fingerprint != fp  # at the stored point only: a second alarm
    (held,) = evaluate_cycle("span1", third, t220, known=known, footprints=footprint).alarming
    assert held.fingerprint == fp
    # a footprint only counts for an alarm that is open
    (new,) = evaluate_cycle("span1", third, t220, known={}, footprints=footprint).alarming
    assert new.fingerprint == alone.fingerprint
    # refused points leave no footprint
    vague = replace(tip, clearance=clr(distance=3.62, sd=1.36))
    assert evaluate_cycle("span1", [vague], t220, known=known).footprints == {}
    # and a refused point on the footprint holds nothing: a footprint never keeps an alarm
    # from resolving (the demo's crane alarm stayed open after the crane had gone)
    doubt = replace(hook(256.103), clearance=clr(distance=10.25, sd=1.36))
    held_nothing = evaluate_cycle("span1", [doubt], t220, known=known, footprints=footprint)
    assert held_nothing.refusals and fp not in held_nothing.fingerprints_seen


def test_a_part_never_measured_before_takes_the_alarm_its_box_overlaps(
    t220: ThresholdsConfig,
) -> None:
    # Measured by the soak: the alarm's cycles had measured only the crane's hook block; then
    # only its jib tip measured, 8 m (70 sigma_x) from every point the alarm knew.
    crane_box = (298.0, 31.0, 849.0, 496.0)
    known = {"span1:clearance:-7:128": (-12.82, 260.28)}
    footprint = {
        "span1:clearance:-7:128": Footprint(
            ((-12.59, 256.43), (-12.79, 256.08)), ((300.0, 33.0, 850.0, 497.0),)
        )
    }
    cov_tip = np.diag([0.117, 6.623, 0.1]) ** 2

    def tip(y: float, box: tuple[float, float, float, float] | None) -> MeasuredObject:
        at = obj(clr(distance=3.68), (-4.51, y), cov=cov_tip, height=20.5)
        return replace(at, group="baseline:0", region_left=box)

    def fingerprint(o: MeasuredObject) -> str:
        (d,) = evaluate_cycle("span1", [o], t220, known=known, footprints=footprint).alarming
        return d.fingerprint

    assert fingerprint(tip(260.48, crane_box)) == "span1:clearance:-7:128"
    # without its box, or with a box elsewhere in the image: another object
    assert fingerprint(tip(260.48, None)) != "span1:clearance:-7:128"
    assert fingerprint(tip(260.48, (1200.0, 31.0, 1400.0, 496.0))) != "span1:clearance:-7:128"
    # in the same box but 40 m behind the crane: another object
    assert fingerprint(tip(300.0, crane_box)) != "span1:clearance:-7:128"
    with pytest.raises(ValueError, match="region_overlap"):
        RuleParams(region_overlap=0.0)


# ---------------------------------------------------------------- storage mapping


def test_decision_maps_onto_clearance_observation(t220: ThresholdsConfig) -> None:
    cat = Catenary.from_sag("A", [0, 0, 30], [300, 0, 30], 9.0)
    X = np.array([150.0, 0.5, 18.0])  # a crane top 3 m below the lowest point of phase A
    cov = np.diag([0.01, 0.01, 0.04])
    m = MeasuredObject("crane", (150.0, 0.5, 18.0), cov, clearance_to(cat, X, cov), 18.0)
    result = evaluate_cycle("span12", [m], t220)
    (decision,) = result.alarming
    assert decision.severity == "critical"
    at = datetime(2026, 1, 1, tzinfo=UTC)
    dto = decision.to_observation(at, snapshot_path="s.jpg", measurement_id=7)
    assert isinstance(dto, ClearanceObservation)
    assert dto.fingerprint == clearance_fingerprint("span12", 150.0, 0.5) == decision.fingerprint
    assert dto.clearance_m == pytest.approx(decision.clearance_m)
    assert dto.conductor == "A" and dto.view == "span12" and dto.seen_at == at
    assert dto.position_gcs == (150.0, 0.5, 18.0) and dto.height_m == 18.0
    assert dto.snapshot_path == "s.jpg" and dto.measurement_id == 7
    assert result.fingerprints_seen == {decision.fingerprint}


def test_clear_decision_has_no_observation(t220: ThresholdsConfig) -> None:
    result = evaluate_cycle("v", [obj(clr())], t220)
    (decision,) = result.decisions
    assert decision.severity is None and not decision.alarms
    assert result.fingerprints_seen == frozenset()
    with pytest.raises(ValueError, match="clear"):
        decision.to_observation(datetime.now(UTC))


# ---------------------------------------------------------------- device faults


def test_device_fault_decisions() -> None:
    faults = [
        DeviceFault("camera_offline", "no RTSP frames for 30 s", camera="left"),
        DeviceFault("camera_offline", "connection refused", camera="right"),
        DeviceFault("no_active_calibration"),
    ]
    decisions = device_decisions("span12", faults)
    assert [d.code for d in decisions] == ["camera_offline", "no_active_calibration"]
    offline = decisions[0]
    assert offline.severity == "critical"
    assert offline.fingerprint == "span12:device:camera_offline"
    assert "left camera" in offline.message and "right camera" in offline.message
    assert decisions[1].severity == "warning"
    moved = device_decisions("v", [DeviceFault("camera_moved", "pan off by 2.1 deg", "left")])
    assert moved[0].code == "camera_moved" and "2.1 deg" in moved[0].message


def test_unknown_device_code_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown device fault"):
        device_decisions("v", [DeviceFault("lens_dirty")])  # type: ignore[arg-type]


def test_resolved_device_codes() -> None:
    assert resolved_device_codes([]) == {
        "camera_offline",
        "camera_moved",
        "no_active_calibration",
        "view_obscured",
    }
    offline = [DeviceFault("camera_offline")]
    assert resolved_device_codes(offline) == frozenset()  # cannot tell it has not moved
    checked = ["no_active_calibration", "camera_offline"]
    assert resolved_device_codes(offline, checked) == {"no_active_calibration"}


def test_faulted_cycle_yields_no_clearance_decisions(t220: ThresholdsConfig) -> None:
    critical = obj(clr(distance=0.5))
    ok = evaluate_cycle("v", [critical], t220)
    assert ok.clearance_evaluated and len(ok.alarming) == 1
    faulted = evaluate_cycle("v", [critical], t220, faults=[DeviceFault("camera_moved")])
    assert not faulted.clearance_evaluated
    assert faulted.decisions == () and faulted.refusals == () and faulted.alarming == ()
    assert faulted.fingerprints_seen == frozenset()
    assert [d.code for d in faulted.device] == ["camera_moved"]
    assert faulted.observations(datetime.now(UTC)) == []


def test_rule_params_are_validated() -> None:
    with pytest.raises(ValueError, match="k_sigma"):
        RuleParams(k_sigma=-1.0)
    with pytest.raises(ValueError, match="cell_m"):
        RuleParams(cell_m=0.0)
    with pytest.raises(ValueError, match="bound_sigmas"):
        RuleParams(k_sigma=2.0, bound_sigmas=1.0)  # the bound must be the wider test
