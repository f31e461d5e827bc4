"""Geometry: wrap, signed angle, rotation convention."""

import math

import numpy as np
import pytest

from continuum_servo.geometry import (
    all_finite,
    angle_of,
    rotate,
    rotation_matrix,
    signed_angle,
    unsigned_angle,
    wrap_angle,
)


@pytest.mark.parametrize(
    ("angle", "expected"),
    [
        (0.0, 0.0),
        (math.pi, -math.pi),
        (-math.pi, -math.pi),
        (3 * math.pi / 2, -math.pi / 2),
        (-3 * math.pi / 2, math.pi / 2),
        (7.0, 7.0 - 2 * math.pi),
        (-1e-18, -1e-18),
    ],
)
def test_wrap_angle_half_open_interval(angle, expected):
    assert wrap_angle(angle) == pytest.approx(expected, abs=1e-15)
    assert -math.pi <= wrap_angle(angle) < math.pi


def test_wrap_angle_array_shape_kept():
    a = np.linspace(-20, 20, 101).reshape(1, 101)
    w = wrap_angle(a)
    assert w.shape == a.shape
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)


def test_positive_rotation_turns_x_toward_y_clockwise_on_screen():
    # y points down, so +x -> +y is a clockwise turn as seen on screen.
    np.testing.assert_allclose(rotate([1.0, 0.0], math.pi / 2), [0.0, 1.0], atol=1e-15)
    assert np.allclose(rotation_matrix(0.3) @ rotation_matrix(-0.3), np.eye(2))


def test_signed_angle_rotates_first_onto_second():
    rng = np.random.default_rng(1)
    for _ in range(200):
        a = rng.normal(size=2)
        theta = rng.uniform(-math.pi, math.pi)
        b = 2.5 * rotate(a, theta)
        assert signed_angle(a, b) == pytest.approx(theta, abs=1e-12)


def test_signed_angle_sign_and_unsigned_loses_it():
    a = np.array([1.0, 0.0])
    b = rotate(a, -math.radians(60))
    assert math.degrees(signed_angle(a, b)) == pytest.approx(-60)
    assert math.degrees(unsigned_angle(a, b)) == pytest.approx(60)


def test_one_pair_gives_the_batch_angle_bit_for_bit():
    # One pair takes a path on Python floats; a batch row must give the very same float.
    rng = np.random.default_rng(2)
    special = [0.0, -0.0, 5e-324, 1e-300, -1e300, 3.0, math.inf, -math.inf, math.nan]
    pairs = [rng.choice(special, (2, 2)) for _ in range(300)]
    pairs += [rng.normal(0.0, 10.0 ** rng.uniform(-200, 200), (2, 2)) for _ in range(300)]
    a, b = np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])
    with np.errstate(all="ignore"):
        batch = signed_angle(a, b)
        one = np.array([signed_angle(x, y) for x, y in zip(a, b, strict=True)])
    assert np.array_equal(one, batch, equal_nan=True)
    # the sign of a zero is part of the value; a NaN's sign bit is not (numpy's SIMD
    # paths differ between CPUs in what they propagate)
    numbers = ~np.isnan(batch)
    assert np.signbit(one[numbers]).tolist() == np.signbit(batch[numbers]).tolist()
    assert np.count_nonzero(batch[numbers] == 0.0) > 10  # the zeros are there to compare


def test_all_finite_is_isfinite_all():
    for values in ([1.0, -2.0], [0.0, math.nan], [[1.0, math.inf]], [], [[-math.inf]]):
        a = np.array(values, dtype=np.float64)
        assert all_finite(a) is bool(np.isfinite(a).all())


def test_zero_vectors_give_zero_angle():
    assert signed_angle([0, 0], [1, 2]) == 0.0
    assert unsigned_angle([0, 0], [1, 2]) == 0.0


def test_angle_of_and_bad_shape():
    assert angle_of([0.0, -2.0]) == pytest.approx(-math.pi / 2)
    with pytest.raises(ValueError, match="shape"):
        signed_angle([1, 2, 3], [1, 2])
