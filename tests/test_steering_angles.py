"""The one module for angles (kinematics/angles.py): wrapping, steering ranges, the path inside them, the flip
rule. Expected values are worked out by hand in the comments."""

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from amrbridge.kinematics.angles import FULL_CIRCLE, HeadingRange, flip, wrap_angle

PI = math.pi


def test_wrap_angle_is_half_open_at_minus_pi():
    assert wrap_angle(PI) == PI and wrap_angle(-PI) == PI  # (−π, π]: −π is written π
    assert wrap_angle(3 * PI / 2) == pytest.approx(-PI / 2)
    assert wrap_angle(3.88) == pytest.approx(3.88 - 2 * PI)


def test_range_bounds_are_checked():
    assert HeadingRange.of(None, None) == FULL_CIRCLE and FULL_CIRCLE.full
    assert not HeadingRange.of(-2.5, None).full
    with pytest.raises(ValueError, match="min -4"):
        HeadingRange(-4.0, 1.0)
    with pytest.raises(ValueError, match="min 1.0 > max 0.5"):
        HeadingRange(1.0, 0.5)
    with pytest.raises(ValueError, match="finite"):
        HeadingRange(math.nan, 1.0)


def test_place_and_clamp():
    r = HeadingRange(-2.5, 2.5)
    assert r.place(2.4) == 2.4
    assert r.place(2.4 + 2 * PI) == pytest.approx(2.4)  # any turn of the same heading
    assert r.place(3.0) is None  # in the ±π gap
    assert r.clamp(3.0) == 2.5  # 0.5 from 2.5, 0.78 from −2.5 (through ±π)
    assert r.clamp(-3.0) == -2.5
    # −π and π are one heading: inside a range that reaches −π, named −π there
    assert HeadingRange(-PI, 0.0).place(PI) == -PI
    assert HeadingRange(0.0, PI).place(-PI) == PI
    assert HeadingRange(-1.0, 1.0).place(1.0 + 1e-12) == 1.0  # on the limit within ANGLE_EPS


def test_path_inside_the_range_goes_the_long_way_when_the_short_one_leaves_it():
    r = HeadingRange(-2.5, 2.5)
    # 2.4 → −2.4: the short way (+1.48 through ±π) leaves the range; the way inside is −4.8 through 0
    assert r.path(2.4, -2.4) == pytest.approx(-4.8)
    assert FULL_CIRCLE.path(2.4, -2.4) == pytest.approx(2 * PI - 4.8)
    assert FULL_CIRCLE.path(3.0, -3.0) == pytest.approx(2 * PI - 6.0)  # through ±π: 0.283 rad


def test_flip_rule_nearest_inside_the_range():
    # wanted 2.8 on ±2.5: only its flip 2.8 − π = −0.342 fits, whatever the current heading
    f = flip([2.8], [2.3], HeadingRange(-2.5, 2.5))
    assert f.inside and f.sign == -1.0 and f.headings[0] == pytest.approx(2.8 - PI)
    # on the whole circle from 2.3, 2.8 itself is nearer (0.5 vs 2.64)
    f = flip([2.8], [2.3])
    assert f.sign == 1.0 and f.headings[0] == pytest.approx(2.8)
    # from 2.4 on ±2.5, wanted −2.4: itself 4.8 away inside the range, the flip 0.742 only 1.66
    f = flip([-2.4], [2.4], HeadingRange(-2.5, 2.5))
    assert f.sign == -1.0 and f.headings[0] == pytest.approx(-2.4 + PI)
    # the same on the whole circle: −2.4 is 1.48 away through ±π
    assert flip([-2.4], [2.4]).headings[0] == pytest.approx(-2.4)


def test_flip_rule_without_a_current_heading_takes_the_one_in_half_circle():
    assert flip([-3.04], None).headings[0] == pytest.approx(-3.04 + PI)
    assert flip([-3.04], None).sign == -1.0
    assert flip([1.2], None).headings[0] == pytest.approx(1.2)
    assert flip([PI / 2], None).sign == 1.0  # a tie keeps the wanted direction
    # unless the range says otherwise: on [1, 2.5] only 2.0 fits, though −1.14 is nearer 0
    assert flip([2.0 - PI], None, HeadingRange(1.0, 2.5)).headings[0] == pytest.approx(2.0)


def test_flip_rule_for_a_group_flips_every_wheel_together():
    # two coupled wheels wanting 1.5 and 1.7 from 0: as they are, the larger turn is 1.7; flipped
    # (−1.64, −1.44) it is 1.64 — both flip, even though 1.5 alone would not
    f = flip([1.5, 1.7], [0.0, 0.0])
    assert f.sign == -1.0
    assert f.headings == pytest.approx((1.5 - PI, 1.7 - PI))


def test_flip_rule_reports_when_neither_fits():
    f = flip([PI / 2], [0.0], HeadingRange(-0.5, 0.5))  # sideways with ±0.5 rad: neither π/2 nor −π/2
    assert not f.inside


@settings(max_examples=300, deadline=None)
@given(h=st.floats(-10, 10), cur=st.floats(-PI, PI), lo=st.floats(-PI, 0), hi=st.floats(0, PI))
def test_flip_choice_is_inside_and_same_line(h, cur, lo, hi):
    r = HeadingRange(lo, hi)
    f = flip([h], [r.clamp(cur)], r)
    if f.inside:
        g = f.headings[0]
        assert lo - 1e-9 <= g <= hi + 1e-9
        # the same line of rolling, the sign saying which way along it
        assert f.sign * math.cos(g - h) == pytest.approx(1.0, abs=1e-9)
    else:  # then neither representation is inside
        for c in (wrap_angle(h), wrap_angle(h + PI)):
            assert not (lo + 1e-9 < c < hi - 1e-9)
