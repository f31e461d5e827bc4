"""Constant-curvature kinematics and the model image Jacobian against closed forms."""

import math

import numpy as np
import pytest

from continuum_servo.camera import PinholeCamera
from continuum_servo.kinematics import (
    TendonSection,
    bending_from_curvature,
    bending_from_tendons,
    curvature_from_bending,
    image_jacobian,
    image_jacobian_fd,
    project_point,
    tendons_from_bending,
    tip_pose_from_bending,
)

SECTION = TendonSection(length_mm=20.0, tendon_radius_mm=0.8, n_tendons=4)
CAMERA = PinholeCamera()


def test_ninety_degree_bend_closed_form():
    length = SECTION.length_mm
    for phi in (0.0, math.pi / 2, 2.0):
        pose = tip_pose_from_bending(
            bending_from_curvature(math.pi / 2 / length, phi, length), length
        )
        side = 2 * length / math.pi
        np.testing.assert_allclose(
            pose[:3, 3], [side * math.cos(phi), side * math.sin(phi), side], atol=1e-12
        )
        # The tip tangent points sideways, along the bending direction.
        np.testing.assert_allclose(pose[:3, 2], [math.cos(phi), math.sin(phi), 0.0], atol=1e-12)
        np.testing.assert_allclose(pose[:3, :3].T @ pose[:3, :3], np.eye(3), atol=1e-12)


def test_straight_limit_is_exact_and_continuous():
    pose0 = tip_pose_from_bending([0.0, 0.0], 20.0)
    np.testing.assert_array_equal(pose0[:3, 3], [0.0, 0.0, 20.0])
    np.testing.assert_array_equal(pose0[:3, :3], np.eye(3))
    # Either side of the series switch the pose is continuous.
    # Series and closed form agree where they switch over (1e-2 rad).
    a = tip_pose_from_bending([1e-2 - 1e-13, 0.0], 20.0)
    b = tip_pose_from_bending([1e-2 + 1e-13, 0.0], 20.0)
    assert np.abs(a - b).max() < 1e-11
    tiny = tip_pose_from_bending([1e-9, -1e-9], 20.0)
    assert np.all(np.isfinite(tiny))


def test_small_bend_matches_arc_formula():
    kappa, phi, length = 0.004, 0.7, 20.0
    pose = tip_pose_from_bending(bending_from_curvature(kappa, phi, length), length)
    t = kappa * length
    expected = [
        math.cos(phi) * (1 - math.cos(t)) / kappa,
        math.sin(phi) * (1 - math.cos(t)) / kappa,
        math.sin(t) / kappa,
    ]
    np.testing.assert_allclose(pose[:3, 3], expected, rtol=1e-12, atol=1e-14)


def test_tendon_round_trip_and_antagonistic_symmetry():
    rng = np.random.default_rng(7)
    for _ in range(50):
        b = rng.uniform(-1.5, 1.5, size=2)
        q = tendons_from_bending(b, SECTION)
        # Antagonistic pairs (180 degrees apart) move by equal and opposite amounts.
        np.testing.assert_allclose(q[0], -q[2], atol=1e-12)
        np.testing.assert_allclose(q[1], -q[3], atol=1e-12)
        np.testing.assert_allclose(bending_from_tendons(q, SECTION), b, atol=1e-12)
        # Pulling all tendons equally does not bend the section.
        np.testing.assert_allclose(bending_from_tendons(q + 0.3, SECTION), b, atol=1e-12)
    kappa, phi = curvature_from_bending([0.0, -0.4], 20.0)
    assert kappa == pytest.approx(0.02)
    assert phi == pytest.approx(-math.pi / 2)


def test_pulling_a_tendon_bends_toward_it():
    q = np.array([0.5, 0.0, -0.5, 0.0])
    b = bending_from_tendons(q, SECTION)
    pose = tip_pose_from_bending(b, SECTION.length_mm)
    assert pose[0, 3] > 0 and abs(pose[1, 3]) < 1e-12


@pytest.mark.parametrize("pixel", [None, (250.0, 100.0), (30.0, 350.0)])
def test_analytic_jacobian_matches_finite_differences(pixel):
    rng = np.random.default_rng(3)
    for q in [np.zeros(4), rng.uniform(-0.5, 0.5, 4), np.array([1e-7, 0, 0, 0])]:
        j = image_jacobian(q, SECTION, CAMERA, pixel=pixel, depth_mm=12.0)
        j_fd = image_jacobian_fd(q, SECTION, CAMERA, pixel=pixel, depth_mm=12.0)
        np.testing.assert_allclose(j, j_fd, rtol=1e-6, atol=1e-5)


def test_jacobian_straight_centre_closed_form():
    # Straight section, image centre, depth Z: bending by db about the tip moves the tip
    # laterally by L/2 db and turns it by db, so a centre point moves by
    # -f (L / (2 Z) + 1) db; with db = A^+ dq.
    z = 15.0
    f = CAMERA.focal_px
    j = image_jacobian(np.zeros(4), SECTION, CAMERA, depth_mm=z)
    expected = -f * (SECTION.length_mm / (2 * z) + 1.0) * SECTION.bending_matrix
    np.testing.assert_allclose(j, expected, rtol=1e-12, atol=1e-9)


def test_project_point_on_axis_hits_centre():
    pose = tip_pose_from_bending([0.0, 0.0], 20.0)
    np.testing.assert_allclose(project_point(pose, [0, 0, 50.0], CAMERA), CAMERA.centre_px)


def test_bad_section_and_shapes_raise():
    with pytest.raises(ValueError, match="n_tendons"):
        TendonSection(n_tendons=2)
    with pytest.raises(ValueError, match="q_mm"):
        bending_from_tendons(np.zeros(3), SECTION)
    with pytest.raises(ValueError, match="depth_mm"):
        image_jacobian(np.zeros(4), SECTION, CAMERA, depth_mm=0.0)
