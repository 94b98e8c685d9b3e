"""The depth renderer's kernels (sim/_render_kernels.py) against its plain-NumPy reference, and rotated boxes.

Axis-aligned scenes must render bit-identically on both paths (np.array_equal on the uint16 frames):
the kernel shares the reference's ray directions and reciprocals and only multiplies, compares and
selects. Rotated boxes are compared within 1 mm (the kernel's box-frame rotation may be fused into
one rounding by fastmath's `contract`); in practice they are equal too.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from filters.frames import rot_z
from occupancy.geometry import DepthCamera
from sim.depth_camera import Box, DepthRenderer, World, ray_depth_reference, rotated_wall, staircase_wall, wall_ahead

QVGA = DepthCamera.xtion(320)
CENTRED = DepthCamera(width=64, height=48, fx=50.0, fy=50.0, cx=32.0, cy=24.0, range_min_m=0.2, range_max_m=8.0)
"""A camera whose column 32 and row 24 look exactly along its axes: rays with zero x or y components."""


def random_box(rng: np.random.Generator, around: np.ndarray, spread_m: float, yaw: bool) -> Box:
    centre = around + rng.uniform(-spread_m, spread_m, 3)
    half = rng.uniform(0.02, 1.5, 3)
    return Box(tuple(centre - half), tuple(centre + half), float(rng.uniform(-math.pi, math.pi)) if yaw else 0.0)


def camera_origin_and_axis(camera: DepthCamera, position: np.ndarray, yaw: float, roll: float,
                           pitch: float) -> tuple[np.ndarray, np.ndarray]:
    """Where the camera is and where it looks, in NED (as DepthRenderer places it)."""
    R_h_c, p_h_c = camera.pose_h(roll, pitch)
    return position + rot_z(yaw) @ p_h_c, (rot_z(yaw) @ R_h_c)[:, 2]


def random_scene(rng: np.random.Generator, origin: np.ndarray, axis: np.ndarray, yaw: bool = False) -> World:
    """Boxes all around the camera (many partly behind it), sometimes one holding it, sometimes one touching it."""
    boxes = [random_box(rng, origin, 4.0, yaw and rng.random() < 0.5) for _ in range(rng.integers(1, 25))]
    if rng.random() < 0.3:  # the camera inside a box: the box is not seen from within
        half = rng.uniform(0.3, 2.0, 3)
        boxes.append(Box(tuple(origin - half), tuple(origin + half)))
    if rng.random() < 0.3:
        # A face within a millimetre of the camera, across the axis it looks along most: depths
        # near 0 (invalid) must still hide what is behind them; just behind the camera, nothing.
        # Sometimes a sheet thinner than that, which rays cross entirely at depths below 1 mm.
        k = int(np.argmax(np.abs(axis)))
        lo, hi = origin - 1.5, origin + 1.5
        gap = rng.uniform(-1e-3, 1e-3)
        thickness = 2.0 if rng.random() < 0.5 else rng.uniform(1e-5, 1e-3)
        lo[k], hi[k] = sorted((origin[k] + np.sign(axis[k]) * gap, origin[k] + np.sign(axis[k]) * (gap + thickness)))
        boxes.append(Box(tuple(lo), tuple(hi)))
    floor = float(rng.uniform(origin[2] + 0.2, origin[2] + 3.0)) if rng.random() < 0.7 else None
    return World(tuple(boxes), floor_z_m=floor)


def random_camera(rng: np.random.Generator) -> DepthCamera:
    width, height = int(rng.integers(16, 80)), int(rng.integers(12, 60))
    f = float(rng.uniform(20.0, 80.0))
    centred = rng.random() < 0.5  # integer principal point: a column and a row with zero ray components
    cx = float(width // 2) if centred else float(rng.uniform(0.3, 0.7) * width)
    cy = float(height // 2) if centred else float(rng.uniform(0.3, 0.7) * height)
    return DepthCamera(width=width, height=height, fx=f, fy=f * float(rng.uniform(0.9, 1.1)), cx=cx, cy=cy,
                       range_min_m=float(rng.uniform(0.0, 0.6)), range_max_m=float(rng.uniform(2.0, 12.0)))


def random_pose(rng: np.random.Generator) -> tuple[np.ndarray, float, float, float]:
    if rng.random() < 0.25:  # level and facing north: world directions with exact zeros
        return rng.uniform(-3.0, 3.0, 3), 0.0, 0.0, 0.0
    yaw, roll, pitch = rng.uniform(-math.pi, math.pi), rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6)
    return rng.uniform(-3.0, 3.0, 3), float(yaw), float(roll), float(pitch)


@pytest.mark.parametrize("seed", range(60))
def test_axis_aligned_scenes_render_bit_identically_to_the_reference(seed: int) -> None:
    rng = np.random.default_rng(seed)
    camera = random_camera(rng) if seed % 4 else QVGA
    for _ in range(4):
        position, yaw, roll, pitch = random_pose(rng)
        renderer = DepthRenderer(camera, random_scene(rng, *camera_origin_and_axis(camera, position, yaw, roll, pitch)))
        kernel = renderer.render(position, yaw, roll, pitch)
        reference = renderer.render_reference(position, yaw, roll, pitch)
        assert kernel.dtype == np.uint16 and kernel.shape == (camera.height, camera.width)
        assert np.array_equal(kernel, reference), f"{np.count_nonzero(kernel != reference)} pixels differ"


def test_rays_parallel_to_faces_from_a_point_on_their_plane_are_handled_like_the_reference() -> None:
    # Level, facing north, a centred camera: column 32 has world y = 0, row 24 world z = 0. The
    # boxes' faces pass through the camera's origin, so 0 * inf = NaN on those rays' axes.
    position = np.array([0.0, 0.0, -1.0])
    origin = position + np.array([CENTRED.p_q_c_m[0], 0.0, 0.0])
    boxes = (Box((2.0, origin[1], -2.0), (2.5, 1.0, origin[2])), Box((3.0, -1.0, origin[2]), (3.2, origin[1], 0.0)),
             Box((1.0, origin[1], origin[2]), (1.5, origin[1] + 0.3, origin[2] + 0.3)))
    for floor in (None, 0.0, float(origin[2])):  # the last: the floor plane through the camera
        renderer = DepthRenderer(CENTRED, World(boxes, floor_z_m=floor))
        _, _, directions = renderer._pose(position, 0.0, 0.0, 0.0)  # noqa: SLF001
        assert np.count_nonzero(directions[1] == 0.0) == CENTRED.height  # the premise: exact zeros
        assert np.count_nonzero(directions[2] == 0.0) == CENTRED.width
        kernel = renderer.render(position, 0.0)
        assert np.array_equal(kernel, renderer.render_reference(position, 0.0))
        assert np.count_nonzero(kernel) > 0


def test_a_camera_exactly_on_a_face_sees_through_the_box_like_the_reference() -> None:
    # The rays enter at depth 0, and a hit needs near > 0: the box behind the lens is not seen.
    position = np.array([0.0, 0.0, -1.0])
    x = position[0] + QVGA.p_q_c_m[0]
    world = World((Box((x, -1.0, -2.0), (x + 1.0, 1.0, 0.0)), wall_ahead(2.0)), floor_z_m=None)
    renderer = DepthRenderer(QVGA, world)
    depth = renderer.render(position, 0.0)
    assert np.array_equal(depth, renderer.render_reference(position, 0.0))
    assert np.all(depth == 1880)


def test_millimetres_are_rounded_half_to_even_as_np_round() -> None:
    # Level and facing north from x = 0, every ray's world x component is exactly 1, so the depth
    # is the wall's x: 1.0625 m and 1.1875 m are 1062.5 and 1187.5 mm exactly.
    position = np.array([-QVGA.p_q_c_m[0], 0.0, -1.0])
    for face_m, expected_mm in ((1.0625, 1062), (1.1875, 1188)):
        renderer = DepthRenderer(QVGA, World((wall_ahead(face_m),), floor_z_m=None))
        depth = renderer.render(position, 0.0)
        assert np.all(depth == expected_mm)
        assert np.array_equal(depth, renderer.render_reference(position, 0.0))


def test_the_camera_inside_a_box_sees_through_it_on_both_paths() -> None:
    position = np.array([0.0, 0.0, -1.0])
    world = World((Box((-1.0, -1.0, -2.0), (1.0, 1.0, 0.5)), Box((2.0, -1.0, -2.0), (2.2, 1.0, 0.0))), floor_z_m=0.0)
    renderer = DepthRenderer(QVGA, world)
    kernel = renderer.render(position, 0.0)
    assert np.array_equal(kernel, renderer.render_reference(position, 0.0))
    centre = kernel[QVGA.height // 2, QVGA.width // 2]
    assert abs(int(centre) - 1880) <= 1  # the far wall at 2 m, seen from the camera 0.12 m ahead of the vehicle


def test_a_sheet_thinner_than_a_millimetre_right_in_front_of_the_lens_hides_everything() -> None:
    # Every ray crosses it at depths below 1 mm: invalid (below range_min), and nothing behind shows.
    position = np.array([0.0, 0.0, -1.0])
    x = position[0] + QVGA.p_q_c_m[0] + 3e-4
    world = World((Box((x, -1.0, -2.0), (x + 2e-4, 1.0, 0.0)), wall_ahead(2.0)), floor_z_m=0.0)
    renderer = DepthRenderer(QVGA, world)
    depth = renderer.render(position, 0.0)
    assert np.array_equal(depth, renderer.render_reference(position, 0.0))
    assert not depth.any()
    assert DepthRenderer(QVGA, World(world.boxes[1:])).render(position, 0.0).all()


def test_with_noise_and_dropped_pixels_both_paths_give_the_same_frames_for_the_same_seed() -> None:
    rng = np.random.default_rng(11)
    position = np.array([0.0, 0.0, -1.0])
    world = World(tuple(random_box(rng, position, 3.0, False) for _ in range(30)), floor_z_m=0.0)
    kernel = DepthRenderer(QVGA, world, noise_m_per_m2=0.01, invalid_fraction=0.05, seed=7)
    reference = DepthRenderer(QVGA, world, noise_m_per_m2=0.01, invalid_fraction=0.05, seed=7)
    noiseless = DepthRenderer(QVGA, world)
    for n in range(5):
        pose = (position + [0.1 * n, 0.0, 0.0], 0.3 * n, 0.05 * n, -0.04 * n)
        frame = kernel.render(*pose)
        assert np.array_equal(frame, reference.render_reference(*pose))
        clean = noiseless.render(*pose)
        assert np.count_nonzero(frame != clean) > 0.3 * np.count_nonzero(clean)  # the noise is really on
    for only_noise, only_drops in ((0.01, 0.0), (0.0, 0.05)):
        a = DepthRenderer(QVGA, world, only_noise, only_drops, seed=3)
        b = DepthRenderer(QVGA, world, only_noise, only_drops, seed=3)
        assert np.array_equal(a.render(position, 0.2), b.render_reference(position, 0.2))


@pytest.mark.parametrize("seed", range(20))
def test_rotated_boxes_render_like_the_reference_within_1_mm(seed: int) -> None:
    rng = np.random.default_rng(1000 + seed)
    camera = random_camera(rng) if seed % 4 else QVGA
    for _ in range(3):
        position, yaw, roll, pitch = random_pose(rng)
        origin, axis = camera_origin_and_axis(camera, position, yaw, roll, pitch)
        renderer = DepthRenderer(camera, random_scene(rng, origin, axis, yaw=True))
        kernel = renderer.render(position, yaw, roll, pitch).astype(np.int32)
        reference = renderer.render_reference(position, yaw, roll, pitch).astype(np.int32)
        assert np.array_equal(kernel > 0, reference > 0)
        assert np.abs(kernel - reference).max() <= 1


@pytest.mark.parametrize("quarter_turns", [1, -1, 3])
def test_a_box_turned_by_90_degrees_renders_like_the_axis_aligned_box_with_swapped_extents(quarter_turns: int) -> None:
    centre, half = np.array([2.5, 0.4, -1.2]), np.array([0.6, 0.15, 0.5])
    turned = Box(tuple(centre - half), tuple(centre + half), yaw_rad=quarter_turns * math.pi / 2)
    swapped = half[[1, 0, 2]]
    aligned = Box(tuple(centre - swapped), tuple(centre + swapped))
    np.testing.assert_allclose(turned.corners_ned_m()[:, :2].min(axis=0), aligned.min_ned_m[:2], atol=1e-12)
    for position, yaw in ((np.array([0.0, 0.0, -1.0]), 0.0), (np.array([0.3, -1.0, -1.4]), 0.5)):
        a = DepthRenderer(QVGA, World((turned,))).render(position, yaw).astype(np.int32)
        b = DepthRenderer(QVGA, World((aligned,))).render(position, yaw).astype(np.int32)
        assert np.count_nonzero(b) > 1000
        assert np.abs(a - b).max() <= 1


def test_a_wall_turned_45_degrees_seen_head_on_is_at_its_distance_everywhere() -> None:
    # The vehicle faces 45 degrees; the wall's near face is 2 m ahead along that direction and
    # perpendicular to it, so every pixel on it has camera depth 2 - 0.12 m (the camera's offset).
    wall = wall_ahead(2.0, yaw_rad=math.radians(45))
    assert wall.yaw_rad == pytest.approx(math.radians(45))
    depth = DepthRenderer(CENTRED, World((wall,), floor_z_m=None)).render(np.array([0.0, 0.0, -1.0]), math.radians(45))
    assert depth[CENTRED.height // 2, CENTRED.width // 2] == 1880
    assert np.all(np.abs(depth.astype(np.int32) - 1880) <= 1)  # a plane square to the axis: constant depth


def test_a_wall_at_45_degrees_seen_obliquely_gives_the_analytic_depth_at_the_image_centre() -> None:
    # Mid-plane x - y = 3.5 through (1.5, -2) at 45 degrees; the face towards the vehicle is
    # thickness / 2 nearer along the normal: x - y = 3.5 - 0.1 sqrt(2). The optical axis is the
    # x axis from (0.12, 0): it meets that face at x = 3.5 - 0.1 sqrt(2).
    wall = rotated_wall((1.5, -2.0), math.radians(45), 6.0, thickness_m=0.2)
    depth = DepthRenderer(CENTRED, World((wall,), floor_z_m=None)).render(np.array([0.0, 0.0, -1.0]), 0.0)
    expected_m = 3.5 - 0.1 * math.sqrt(2.0) - 0.12
    assert depth[CENTRED.height // 2, CENTRED.width // 2] == round(expected_m * 1000.0)
    # the wall recedes towards the east (x = c + y): a pixel to the left (west) sees a nearer part
    assert 0 < depth[CENTRED.height // 2, CENTRED.width // 2 - 10] < depth[CENTRED.height // 2, CENTRED.width // 2]


def test_rotated_wall_is_one_exact_box_and_staircase_wall_is_kept() -> None:
    wall = rotated_wall((1.5, -2.0), math.radians(30), 4.0, thickness_m=0.3, z_range_m=(-2.0, 0.0))
    np.testing.assert_allclose(wall.centre_ned_m, [1.5 + 2.0 * math.cos(math.radians(30)),
                                                   -2.0 + 2.0 * math.sin(math.radians(30)), -1.0])
    np.testing.assert_allclose(wall.half_extents_m, [2.0, 0.15, 1.0])
    assert wall.yaw_rad == pytest.approx(math.radians(30))
    start = np.array([1.5, -2.0])  # the wall's end faces: its start on the mid-plane is 0 from its footprint
    assert wall.horizontal_distance_m(*start) == pytest.approx(0.0, abs=1e-12)
    normal = np.array([-math.sin(math.radians(30)), math.cos(math.radians(30))])
    assert wall.horizontal_distance_m(*(start + 1.0 * np.array([math.cos(math.radians(30)), math.sin(math.radians(30))])
                                        + 0.65 * normal)) == pytest.approx(0.5)
    steps = staircase_wall((1.5, -2.0), math.radians(45), 6.0)
    assert len(steps) == 60 and all(b.yaw_rad == 0.0 for b in steps)


def test_a_box_that_projects_outside_the_image_or_lies_behind_costs_nothing_and_hides_nothing() -> None:
    position = np.array([0.0, 0.0, -1.0])
    behind = Box((-3.0, -1.0, -2.0), (-2.0, 1.0, 0.0))
    aside = Box((1.0, 5.0, -2.0), (1.5, 6.0, 0.0))
    ahead = Box((2.0, -0.5, -2.0), (2.2, 0.5, 0.0))
    renderer = DepthRenderer(QVGA, World((behind, aside, ahead)))
    depth = renderer.render(position, 0.0)
    bounds = renderer._bounds  # noqa: SLF001
    assert np.all(bounds[0] == 0) and bounds[1, 0] >= bounds[1, 1]  # culled: no pixel is tested
    assert 0 < bounds[2, 0] < bounds[2, 1] < QVGA.width
    assert np.array_equal(depth, renderer.render_reference(position, 0.0))


def test_the_frame_does_not_depend_on_the_order_of_the_boxes() -> None:
    rng = np.random.default_rng(5)
    position = np.array([0.0, 0.0, -1.0])
    boxes = [random_box(rng, position, 3.0, rng.random() < 0.5) for _ in range(20)]
    a = DepthRenderer(QVGA, World(tuple(boxes))).render(position, 0.4, 0.1, 0.1)
    b = DepthRenderer(QVGA, World(tuple(reversed(boxes)))).render(position, 0.4, 0.1, 0.1)
    assert np.array_equal(a, b)


def test_ray_depth_reference_is_the_camera_depth_of_a_plane() -> None:
    # Directions at unit camera depth: the ray parameter is the depth, also off the optical axis.
    directions = np.array([[1.0, 1.0, 1.0], [0.0, 0.5, -0.5], [0.0, 0.2, 0.3]])
    t = ray_depth_reference(np.zeros(3), directions, World((Box((2.0, -5.0, -5.0), (3.0, 5.0, 5.0)),), None))
    np.testing.assert_array_equal(t, [2.0, 2.0, 2.0])


def test_invalid_inputs_are_refused_with_the_culprit_named() -> None:
    with pytest.raises(ValueError, match="min corner"):
        Box((1.0, 0.0, 0.0), (0.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="finite"):
        Box((0.0, 0.0, 0.0), (1.0, 1.0, math.nan))
    with pytest.raises(ValueError, match="range"):
        DepthRenderer(replace(QVGA, range_max_m=70.0), World())
    renderer = DepthRenderer(QVGA, World())
    with pytest.raises(ValueError, match="position"):
        renderer.render(np.array([0.0, math.inf, -1.0]), 0.0)
    with pytest.raises(ValueError, match="position"):
        renderer.render(np.zeros(2), 0.0)
