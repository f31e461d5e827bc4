"""The rendered endoscope view against closed-form pinhole geometry; roll; determinism."""

import copy
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from continuum_servo.geometry import signed_angle
from continuum_servo.kinematics import image_jacobian, tendons_from_bending
from continuum_servo.sim import PRESETS, Environment, SimulatedCatheter, load_environment
from continuum_servo.sim.render import (
    _noise_parts,
    _standard_normals,
    distort_normalized,
    undistort_normalized,
)
from continuum_servo.sim.scene import build_fixture

NO_FRICTION = {"mu": 0.0, "backlash_mm": 0.0, "hysteresis_mm": 0.0}
F_PX = 200.0 / math.tan(math.radians(50.0))  # focal length of the 400 px wide, 100 deg camera
CENTRE = np.array([199.5, 189.5])
L_MM, D_MM = 20.0, 15.0


def _settle(sim: SimulatedCatheter, q_mm: np.ndarray, frames: int = 60) -> np.ndarray:
    frame = None
    for _ in range(frames):
        frame = sim.step(q_mm)
    return frame


def _aruco_corners(frame: np.ndarray) -> np.ndarray:
    """The four corners (4, 2) of the one ArUco marker in a frame, sub-pixel refined."""
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    detector = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), params
    )
    corners, ids, _ = detector.detectMarkers(frame)
    assert ids is not None and list(ids.ravel()) == [0]
    return corners[0].reshape(4, 2).astype(np.float64)


def _aruco_centre(frame: np.ndarray) -> np.ndarray:
    """Marker centre in a frame: the intersection of the detected corners' diagonals."""
    c = _aruco_corners(frame)
    # Solve c0 + s (c2 - c0) = c1 + t (c3 - c1).
    a = np.stack([c[2] - c[0], c[1] - c[3]], axis=1)
    s, _ = np.linalg.solve(a, c[1] - c[0])
    return c[0] + s * (c[2] - c[0])


def _hand_projection(bending: tuple[float, float], marker_mm: np.ndarray) -> np.ndarray:
    """Pinhole image of the marker after a planar bend about y (b_x) or x (b_y), by hand."""
    bx, by = bending
    if by == 0.0:
        c, s = math.cos(bx), math.sin(bx)
        rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # R_y(theta)
        pos = L_MM * np.array([(1 - c) / bx, 0.0, s / bx])
    else:
        c, s = math.cos(by), math.sin(by)
        rot = np.array([[1, 0, 0], [0, c, s], [0, -s, c]])  # R_x(-theta)
        pos = L_MM * np.array([0.0, (1 - c) / by, s / by])
    p = rot.T @ (marker_mm - pos)
    return F_PX * p[:2] / p[2] + CENTRE


def _ideal_env(**keys) -> Environment:
    """Geometry only: no friction, creep, motor hunting or LED flicker."""
    keys.setdefault("friction", NO_FRICTION)
    keys["robot"] = {"hunting_mm": 0.0, **keys.get("robot", {})}
    keys["camera"] = {"flicker_std": 0.0, **keys.get("camera", {})}
    keys.setdefault("roll_drift_deg_per_s", 0.0)
    return Environment(**keys)


@pytest.mark.parametrize("bending", [(0.2, 0.0), (0.0, -0.15), (0.0, 0.25)])
def test_known_tip_rotation_moves_the_marker_by_the_pinhole_prediction(bending):
    offset = np.array([100.0, -40.0])
    env = _ideal_env(roll_deg=0.0, scene={"marker_offset_px": tuple(offset)})
    sim = SimulatedCatheter(env, seed=1)
    rest = sim.reset(seed=1)
    marker_mm = np.array([*(offset * D_MM / F_PX), L_MM + D_MM])
    np.testing.assert_allclose(sim.marker_base_mm, marker_mm, atol=0.5 / 12)  # texel rounding
    marker_mm = sim.marker_base_mm
    np.testing.assert_allclose(sim.marker_px(), CENTRE + offset, atol=0.5)
    moved = _settle(sim, tendons_from_bending(np.array(bending), sim.section))
    expected = _hand_projection(bending, marker_mm)
    np.testing.assert_allclose(sim.marker_px(), expected, atol=1e-9)
    rest_expected = CENTRE + marker_mm[:2] * F_PX / D_MM
    seen_rest, seen_moved = _aruco_centre(rest), _aruco_centre(moved)
    np.testing.assert_allclose(seen_rest, rest_expected, atol=1.0)
    np.testing.assert_allclose(seen_moved, expected, atol=1.0)
    assert np.hypot(*(expected - rest_expected)) > 20.0
    np.testing.assert_allclose(seen_moved - seen_rest, expected - rest_expected, atol=1.0)


@pytest.mark.parametrize("roll_deg", [0.0, 60.0, 100.0, 140.0, -35.0, -170.0, 180.0])
@pytest.mark.parametrize("friction", ["ideal", "preset"])
def test_roll_rotates_the_image_motion_by_psi(roll_deg, friction):
    """A command the model predicts to move the image along +x moves it at angle psi."""
    keys = {"roll_deg": roll_deg, "roll_drift_deg_per_s": 0.0}
    if friction == "ideal":
        keys["friction"] = NO_FRICTION
    env = Environment(bends=PRESETS["one-bend"].bends, **keys)
    sim = SimulatedCatheter(env, seed=0)
    # The scene point seen at the image centre at rest, on the fixture plane.
    point = np.array([0.0, 0.0, sim.plane_z_mm])
    jac = image_jacobian(np.zeros(4), sim.section, sim.camera, depth_mm=sim.fixture_distance_mm)
    dq = np.linalg.pinv(jac) @ np.array([60.0, 0.0])
    _settle(sim, dq)
    motion = sim.project_px(point) - sim.camera.centre_px
    assert np.hypot(*motion) > 5.0
    angle = math.degrees(signed_angle([1.0, 0.0], motion))
    assert abs((angle - roll_deg + 180.0) % 360.0 - 180.0) < 2.0


def test_same_seed_and_commands_give_identical_frames():
    env = load_environment("two-bend")
    commands = np.random.default_rng(5).normal(0.0, 0.2, (25, 4))
    runs = []
    for _ in range(2):
        sim = SimulatedCatheter(env, seed=11)
        frames = [sim.reset(seed=11)] + [sim.step(q) for q in commands]
        runs.append(np.stack(frames))
    assert np.array_equal(runs[0], runs[1])
    # built without its reset (a trial's way: it resets with its seed first), the same
    late = SimulatedCatheter(env, seed=11, reset_now=False)
    frames = [late.reset(seed=11)] + [late.step(q) for q in commands]
    assert np.array_equal(np.stack(frames), runs[0])
    other = SimulatedCatheter(env, seed=12)
    assert not np.array_equal(other.reset(seed=12), runs[0][0])
    # reset without a seed continues the constructor's generator, reproducibly
    a, b = SimulatedCatheter(env, seed=3), SimulatedCatheter(env, seed=3)
    assert np.array_equal(a.reset(), b.reset())


def test_per_process_caches_give_what_a_fresh_build_gives(tmp_path: Path):
    """Fixtures and noise draws are kept per process; a hit equals the uncached build."""
    env = load_environment("one-bend")
    first, second = SimulatedCatheter(env, seed=21), SimulatedCatheter(env, seed=21)
    assert second.fixture is first.fixture and not first.fixture.texture.flags.writeable
    scene_seq = np.random.SeedSequence(21).spawn(4)[0]
    fresh = build_fixture(env.scene, env.pinhole_camera, np.random.default_rng(scene_seq))
    assert np.array_equal(first.fixture.texture, fresh.texture)
    np.testing.assert_array_equal(first.fixture.marker_centre_mm, fresh.marker_centre_mm)
    # a hit leaves the generator where the draw would have: the same pool, the same future
    n = 1000
    _standard_normals(np.random.default_rng(8), n)
    hit, fresh_rng = np.random.default_rng(8), np.random.default_rng(8)
    assert np.array_equal(2.5 * _standard_normals(hit, n), fresh_rng.normal(0.0, 2.5, n))
    assert hit.bit_generator.state == fresh_rng.bit_generator.state
    # an image texture rewritten in place is read again
    path = tmp_path / "tex.png"
    cv2.imwrite(str(path), np.full((64, 64), 90, np.uint8))
    textured = env.with_texture(path)
    before = SimulatedCatheter(textured, seed=0).fixture.texture
    cv2.imwrite(str(path), np.full((64, 64), 160, np.uint8))
    after = SimulatedCatheter(textured, seed=0).fixture.texture
    assert before[5, 5] == 90 and after[5, 5] == 160


@pytest.mark.parametrize("noise_std", [0.001, 0.5, 1.0, 2.0, 2.954280940975298, 7.9, 40.0, 300.0])
def test_noise_parts_are_numpys_clipped_rounded_noise(noise_std):
    """The saturating conversion gives NumPy's ``clip(+-rint(s z), 0, 255)`` byte for byte,
    ties (x.5, rounded half to even) and values beyond 255 included."""
    ties = np.array([0.5, 1.5, 2.5, -0.5, -1.5, -2.5, 127.5, 254.5, 255.5, -255.5]) / noise_std
    z = np.concatenate([np.random.default_rng(3).standard_normal(200_000), ties])
    noise = np.rint(noise_std * z)
    pos, neg = _noise_parts(z, noise_std)
    assert pos.dtype == neg.dtype == np.uint8 and pos.shape == neg.shape == z.shape
    assert np.array_equal(pos, np.clip(noise, 0, 255).astype(np.uint8))
    assert np.array_equal(neg, np.clip(-noise, 0, 255).astype(np.uint8))


def test_marker_is_off_centre_and_sized_like_the_paper_view():
    env = load_environment("one-bend")
    for seed in range(6):
        sim = SimulatedCatheter(env, seed=seed)
        frame = sim.reset(seed=seed)
        assert frame.shape == (380, 400) and frame.dtype == np.uint8
        distance = np.hypot(*(sim.marker_px() - sim.camera.centre_px))
        assert 79.0 <= distance <= 131.0
        corners = _aruco_corners(frame)
        sides_px = np.hypot(*(corners - np.roll(corners, 1, axis=0)).T)
        assert np.all((sides_px > 60) & (sides_px < 80))
        np.testing.assert_allclose(_aruco_centre(frame), sim.marker_px(), atol=1.0)


def test_falloff_and_noise_statistics(tmp_path: Path):
    """A uniform texture renders as level * cos^p(alpha); noise has the asked deviation."""
    cv2.imwrite(str(tmp_path / "grey.png"), np.full((64, 64), 200, np.uint8))
    env = _ideal_env(noise_std=0.0, scene={"marker_offset_px": (120.0, 0.0)}).with_texture(
        tmp_path / "grey.png"
    )
    sim = SimulatedCatheter(env, seed=0)
    frame = sim.reset(seed=0).astype(np.float64)
    xs = np.arange(0, 120)  # left half of the middle row, away from the marker
    alpha = np.arctan(np.hypot(xs - 199.5, 0.5) / F_PX)
    expected = 200.0 * np.round(255 * np.cos(alpha) ** 3) / 255
    np.testing.assert_allclose(frame[190, xs], expected, atol=1.0)
    noisy = SimulatedCatheter(env.model_copy(update={"noise_std": 4.0}), seed=0)
    diff = noisy.render().astype(np.float64) - noisy.render().astype(np.float64)
    centre = diff[120:260, 100:300]
    assert np.std(centre) / math.sqrt(2) == pytest.approx(math.sqrt(16 + 1 / 12), rel=0.05)
    assert abs(np.mean(centre)) < 0.1


@pytest.mark.parametrize("auto_exposure", [True, False])
def test_rays_beyond_the_horizon_see_the_dark_tube(auto_exposure):
    camera = {"falloff_power": 0.0, "auto_exposure": auto_exposure}
    env = _ideal_env(roll_deg=0.0, noise_std=0.0, camera=camera)
    sim = SimulatedCatheter(env, seed=0)
    frame = _settle(sim, tendons_from_bending(np.array([1.2, 0.0]), sim.section))
    pose = sim.tip2base
    ys, xs = np.mgrid[0:380:7, 0:400:7]
    rays = np.stack([(xs - 199.5) / F_PX, (ys - 189.5) / F_PX, np.ones_like(xs, float)], -1)
    toward_plane = rays @ pose[:3, :3].T @ [0.0, 0.0, 1.0]
    beyond = toward_plane < -0.02
    assert beyond.any() and (~beyond).any()
    # Light along the axis: cos a (D / d)^2 of the rest level, with d the axial distance.
    cos_a = pose[2, 2]
    gain = 1.0 if auto_exposure else cos_a * (D_MM * cos_a / (L_MM + D_MM - pose[2, 3])) ** 2
    assert np.all(frame[ys[beyond], xs[beyond]] == round(25 * gain))
    seen = frame[ys[~beyond], xs[~beyond]]
    assert np.any(seen != round(25 * gain))  # the fixture, not the tube
    if auto_exposure:
        assert seen.std() > 5


def test_horizon_quick_test_masks_as_the_exact_test():
    """The quick all-corners-see-the-plane test changes no mask (bends near and past it)."""
    from continuum_servo.kinematics import tip_pose_from_bending

    sim = SimulatedCatheter(_ideal_env(noise_std=0.0), seed=0)
    quick = sim._renderer
    exact = copy.copy(quick)
    exact._corner_reach = (math.inf, math.inf)  # nz - inf: never > 1e-6, the exact test runs
    corners = np.array([[0, 0], [399, 0], [399, 379], [0, 379]]) - CENTRE
    rays = np.column_stack([corners / F_PX, np.ones(4)])
    rng = np.random.default_rng(7)
    beyond = 0
    for _ in range(200):  # bends to 1.6 rad: the horizon crosses 0 to 2 of the corners
        angle, theta = rng.uniform(-math.pi, math.pi), rng.uniform(0.0, 1.6)
        pose = tip_pose_from_bending(theta * np.array([math.cos(angle), math.sin(angle)]), L_MM)
        a, b = np.full((380, 400), 128, np.uint8), np.full((380, 400), 128, np.uint8)
        quick._mask_beyond_horizon(pose, a)
        exact._mask_beyond_horizon(pose, b)
        assert np.array_equal(a, b)
        missed = bool(np.any(rays @ pose[2, :3] <= 0.0))  # a corner's ray misses the plane
        assert missed == bool(np.any(b != 128))
        beyond += missed
    assert 20 < beyond < 180  # frames with and without a horizon in view


def test_radial_distortion_moves_the_marker_corners_as_modelled():
    offset = (110.0, 60.0)
    plain = SimulatedCatheter(_ideal_env(scene={"marker_offset_px": offset}), seed=0)
    env = _ideal_env(scene={"marker_offset_px": offset}, camera={"k1": -0.2})
    sim = SimulatedCatheter(env, seed=0)
    frame = sim.reset(seed=0)
    xy_u = (plain.marker_px() - CENTRE) / F_PX
    expected = CENTRE + F_PX * xy_u * (1 - 0.2 * np.sum(xy_u**2))
    np.testing.assert_allclose(sim.marker_px(), expected, atol=1e-9)
    half = sim.fixture.marker_size_mm / 2
    # ArUco corner order: top-left, top-right, bottom-right, bottom-left.
    corners_mm = sim.marker_base_mm + half * np.array(
        [[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]]
    )
    np.testing.assert_allclose(_aruco_corners(frame), sim.project_px(corners_mm), atol=1.0)


def test_dot_marker_gives_colour_frames_with_the_dot_where_modelled():
    env = _ideal_env(noise_std=0.0, scene={"marker": "dot", "marker_offset_px": (-90.0, 50.0)})
    sim = SimulatedCatheter(env, seed=2)
    frame = sim.reset(seed=2)
    assert frame.shape == (380, 400, 3)
    b, g, r = (frame[..., i].astype(int) for i in range(3))
    red = (r > 2 * g + 20) & (r > 2 * b + 20)
    ys, xs = np.nonzero(red)
    np.testing.assert_allclose([xs.mean(), ys.mean()], sim.marker_px(), atol=1.0)


def test_motion_blur_spreads_edges_during_motion():
    base = {"roll_deg": 0.0, "noise_std": 0.0, "robot": {"substeps": 30}}
    sharp = SimulatedCatheter(_ideal_env(**base), seed=0)
    camera = {"exposure_s": 0.03, "blur_samples": 16}
    blurred = SimulatedCatheter(_ideal_env(**base, camera=camera), seed=0)
    q = tendons_from_bending(np.array([0.5, 0.0]), sharp.section)
    frame_sharp, frame_blur = sharp.step(q), blurred.step(q)
    np.testing.assert_allclose(sharp.bending_rad, blurred.bending_rad)
    # The view moves ~50 px in the exposure: the mean of the shifted views loses edge energy.
    energy = [np.sum(np.diff(f.astype(np.float64), axis=1) ** 2) for f in (frame_sharp, frame_blur)]
    assert energy[1] < 0.3 * energy[0]
    # At rest nothing moves during the exposure: the blurred frame equals the sharp one.
    sharp.reset(seed=0)
    blurred.reset(seed=0)
    still = np.zeros(4)
    assert np.array_equal(sharp.step(still), blurred.step(still))


@pytest.mark.parametrize("k1", [-0.2, -0.05, 0.1, 0.4])
def test_undistortion_inverts_distortion_inside_the_image_circle(k1):
    xy = np.random.default_rng(0).uniform(-1.2, 1.2, (2000, 2))
    r2 = np.sum(xy**2, axis=1)
    inside = 1 + 3 * k1 * r2 > 0.05  # the forward map is monotone there
    back = undistort_normalized(distort_normalized(xy, k1), k1)
    np.testing.assert_allclose(back[inside], xy[inside], atol=1e-9)
    if k1 < 0:  # beyond the largest distorted radius 2 / (3 sqrt(-3 k1)) the lens shows nothing
        r_max = 2 / (3 * math.sqrt(-3 * k1))
        assert np.all(np.isnan(undistort_normalized(np.array([[r_max * 1.01, 0.0]]), k1)))


def test_marker_out_of_view_and_points_behind_the_camera():
    env = _ideal_env(roll_deg=0.0, scene={"marker_offset_px": (100.0, 0.0)})
    sim = SimulatedCatheter(env, seed=0)
    assert sim.marker_px() is not None
    # Bending toward -x turns the view away from the marker at +x: it leaves the image.
    _settle(sim, tendons_from_bending(np.array([-0.6, 0.0]), sim.section))
    px = sim.project_px(sim.marker_base_mm)
    assert px[0] > 400 and sim.marker_px() is None
    assert np.all(np.isnan(sim.project_px([0.0, 0.0, 0.0])))  # the base, behind the tip
