"""Occupancy kernels against the plain-NumPy references on seeded random input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from occupancy import _kernels as k
from occupancy import reference as ref
from occupancy.geometry import DepthCamera, Region
from occupancy.map import BofSettings, ObstacleMap, pooled_camera

REGION = Region()


def random_depth(rng, camera, invalid=0.2):
    depth = rng.integers(300, 4200, size=(camera.height, camera.width)).astype(np.uint16)
    depth[rng.random(depth.shape) < invalid] = 0
    return depth


def random_map(rng, density=0.05):
    prob = np.full(REGION.shape, 1e-6, dtype=np.float32)
    mask = rng.random(REGION.shape) < density
    prob[mask] = rng.uniform(0.01, 0.99, int(mask.sum())).astype(np.float32)
    return prob


def test_fast_atan2_is_within_1e_5_rad():
    rng = np.random.default_rng(0)
    x, y = rng.normal(size=10000), rng.normal(size=10000)
    kernel = np.array([k.fast_atan2(a, b) for a, b in zip(y[:500], x[:500], strict=True)])
    np.testing.assert_allclose(kernel, np.arctan2(y[:500], x[:500]), atol=1.5e-5)
    np.testing.assert_allclose(ref.fast_atan2(y, x), np.arctan2(y, x), atol=1.5e-5)


@pytest.mark.parametrize("seed", range(4))
def test_measurement_matches_the_reference(seed):
    rng = np.random.default_rng(seed)
    camera = DepthCamera.xtion(320)
    grid = pooled_camera(camera, 2)
    depth = random_depth(rng, grid)
    roll, pitch = rng.uniform(-0.2, 0.2, 2)
    R_hc, t_h = camera.pose_h(roll, pitch)
    hits = np.zeros(REGION.shape, np.int16)
    block_min = np.empty((grid.height // 4, grid.width // 4), np.float32)
    block_valid = np.empty(block_min.shape, np.int32)
    geo = np.array([REGION.rho_max_m, REGION.d_rho_m, REGION.n_rho, REGION.n_psi, REGION.d_psi_rad, REGION.z_min_m,
                    REGION.d_z_m, REGION.n_z])
    meas = np.array([grid.fx, grid.fy, grid.cx, grid.cy, 0.5, 3.5, 0.8, -math.inf, 4])
    rays = grid.rays_c()
    k.measure(depth, np.ascontiguousarray(rays[..., 0]).ravel(), np.ascontiguousarray(rays[..., 1]).ravel(), R_hc, t_h,
              geo, meas, hits, block_min, block_valid, np.empty((3, depth.size), np.float32),
              np.empty(depth.size, np.int32))
    expected = ref.measure(depth, grid.rays_c(), R_hc, t_h, REGION, 0.5, 3.5, 0.8, -math.inf)
    # float32 in the kernel, float64 here: a point exactly on a bin boundary may land next door
    assert np.abs(hits - expected).sum() <= 0.002 * expected.sum()
    assert hits.sum() == pytest.approx(expected.sum(), rel=1e-3)
    ref_min, ref_valid = ref.block_statistics(depth, 4)
    np.testing.assert_array_equal(block_valid, ref_valid)
    np.testing.assert_allclose(block_min, ref_min, rtol=1e-6)


@pytest.mark.parametrize("seed", range(4))
def test_bof_update_matches_the_reference(seed):
    rng = np.random.default_rng(10 + seed)
    obstacle_map = ObstacleMap()
    obstacle_map.prob[:] = random_map(rng, 0.3)
    obstacle_map.known[:] = rng.uniform(0.0, 1.0, obstacle_map.known.shape)
    before, known_before = obstacle_map.prob.copy(), obstacle_map.known.copy()
    depth = random_depth(rng, obstacle_map.camera, invalid=0.1 if seed % 2 else 0.0)
    if seed >= 2:  # open space above a visible floor: whole blocks without a return, in patches
        rows, cols = depth.shape
        for _ in range(12):
            v, u = int(rng.integers(0, rows // 2)), int(rng.integers(0, cols - 40))
            depth[v:v + 40, u:u + 40] = 0
    obstacle_map.update(depth, 0.05, -0.03, 1.0)
    grid, s = obstacle_map.grid_camera, obstacle_map.settings
    R_hc, t_h = obstacle_map.camera.pose_h(0.05, -0.03)
    pooled = np.empty((grid.height, grid.width), np.uint16)
    k.pool_min(depth, 2, pooled)
    block_min, block_valid = ref.block_statistics(pooled, s.block_px)
    expected, _, free, known = ref.bof_update(
        before, obstacle_map.hits, block_min, block_valid, R_hc.T, t_h, REGION, grid.fx, grid.fy, grid.cx, grid.cy,
        grid.range_min_m, s.block_px, obstacle_map._ring_threshold, s.p_detect, s.p_false_alarm, s.eps,  # noqa: SLF001
        s.min_valid_fraction, s.free_margin_m, known_before, s.no_return_free_m, s.p_no_return_occupied)
    np.testing.assert_allclose(obstacle_map.prob, expected, rtol=1e-5, atol=1e-7)
    if seed >= 2:  # the patches did clear some occupancy (the rule is exercised, not only matched)
        unobserved_by_returns = ~free & (before > 1e-3) & (expected < before * 0.99)
        assert np.any(unobserved_by_returns & (obstacle_map.hits < obstacle_map._ring_threshold[:, None, None]))  # noqa: SLF001
    reach = s.body_half_height_m + 0.5 * REGION.d_z_m  # every layer the body reaches into
    known = ref.footprint_free(known, REGION, obstacle_map.pose, s.body_radius_m, -reach, reach)
    np.testing.assert_allclose(obstacle_map.known, known, atol=1e-7)
    c = REGION.centres_h() - t_h
    depth_c = (c @ R_hc)[..., 2]
    if seed % 2 == 0:  # no invalid pixels: the blind cone is seen free in front of the camera too
        assert np.any(free & (depth_c < grid.range_min_m))


def test_pooling_keeps_the_nearest_valid_depth():
    depth = np.array([[0, 900, 0, 0], [1200, 0, 0, 0]], dtype=np.uint16)
    out = np.empty((1, 2), np.uint16)
    k.pool_min(depth, 2, out)
    assert out.tolist() == [[900, 0]]


@pytest.mark.parametrize("nearest", [False, True])
@pytest.mark.parametrize("seed", range(4))
def test_recentring_matches_the_reference(seed, nearest):
    rng = np.random.default_rng(20 + seed)
    prob = random_map(rng, 0.2)
    obstacle_map = ObstacleMap(settings=BofSettings())
    out = np.empty_like(prob)
    dx, dy, dz, yaw = rng.uniform(-0.3, 0.3, 3).tolist() + [float(rng.uniform(-0.5, 0.5))]
    k.predict(prob, out, obstacle_map._geo, dx, dy, dz, yaw, 0.0, 1.0, 0.0, 1e-6, 1e-6,  # noqa: SLF001
              obstacle_map.ring_rho, obstacle_map.sector_cos, obstacle_map.sector_sin, obstacle_map.layer_z, nearest)
    expected = ref.recentre(prob, REGION, dx, dy, dz, yaw, 1e-6, 1e-6, nearest)
    np.testing.assert_allclose(out, expected, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("climb_m", [0.148, 0.33, -0.27])
def test_recentring_moves_the_grid_by_whole_layers_and_keeps_every_height(climb_m):
    """A layer is copied whole (the rest of the vertical move stays in the pose): what the map holds at a
    height relative to the vehicle is at the same height after the re-centring, not at the nearest
    layer's (up to half a layer off: a beam's underside moved 0.05 m onto a vehicle flying under it)."""
    obstacle_map = ObstacleMap(settings=BofSettings(survival_per_s=1.0, birth_per_s=0.0))
    c = REGION.centres_h()
    beam = (np.abs(c[..., 0] - 1.5) < 0.1) & (np.abs(c[..., 2] + 0.35) < 0.01)  # one layer, 0.35 m up
    obstacle_map.prob[beam] = 0.9
    obstacle_map.pose[0] = 0.31  # far enough along to re-centre
    obstacle_map.pose[2] = climb_m
    before = sorted({round(float(z - climb_m), 9) for z in c[..., 2][obstacle_map.prob > 0.5]})
    obstacle_map.recentre()
    after = sorted({round(float(z - obstacle_map.pose[2]), 9) for z in c[..., 2][obstacle_map.prob > 0.5]})
    assert after == before and abs(obstacle_map.pose[2]) <= 0.5 * REGION.d_z_m + 1e-12


def test_a_pure_rotation_and_small_moves_do_not_resample():
    obstacle_map = ObstacleMap()
    rng = np.random.default_rng(1)
    obstacle_map.prob[:] = random_map(rng)
    before = obstacle_map.prob.copy()
    for _ in range(60):
        obstacle_map.predict((0.0, 0.0, 0.0), 0.8, 1 / 30)  # a 90 degree turn in place
    assert obstacle_map.recentres == 0
    # only survival acted: ratios are uniform where p was well above eps (and outside the blind range)
    rho = np.hypot(*np.moveaxis(REGION.centres_h()[..., :2], -1, 0))
    big = (before > 0.1) & (rho > 1.0)
    ratio = obstacle_map.prob[big] / before[big]
    assert np.allclose(ratio, ratio[0], rtol=1e-3)
    obstacle_map.predict((12.0, 0.0, 0.0), 0.0, 1 / 30)  # 0.4 m: re-centre
    assert obstacle_map.recentres == 1 and np.allclose(obstacle_map.pose, [0, 0, 0, 1, 0])


@pytest.mark.parametrize("seed", range(3))
def test_pose_aware_collision_and_repulsion_match_the_reference(seed):
    rng = np.random.default_rng(30 + seed)
    prob = random_map(rng, 0.1)
    heading = float(rng.uniform(-math.pi, math.pi))
    pose = np.array([*rng.uniform(-0.25, 0.25, 2), float(rng.uniform(-0.2, 0.2)), math.cos(heading), math.sin(heading)])
    m = ObstacleMap()
    got = k.collision_probability(prob, pose, 0.5, -0.3, 0.2, m.ring_rho, m.sector_cos, m.sector_sin, m.layer_z)
    assert got == pytest.approx(ref.collision_probability(prob, REGION, pose), rel=1e-9)
    ax, ay = k.repulsion(prob, pose, 0.5, 0.1, -0.3, 0.2, 0.1, 0.3, m.ring_rho, m.sector_cos, m.sector_sin, m.layer_z)
    assert (ax, ay) == pytest.approx(ref.repulsion(prob, REGION, pose, 0.1, 0.3), rel=1e-6, abs=1e-12)


def test_wrappers_refuse_bad_input():
    obstacle_map = ObstacleMap()
    with pytest.raises(ValueError, match="uint16"):
        obstacle_map.update(np.zeros((240, 320), np.float32), 0.0, 0.0, 1.0)
    with pytest.raises(ValueError, match="uint16"):
        obstacle_map.update(np.zeros((480, 640), np.uint16), 0.0, 0.0, 1.0)
    with pytest.raises(ValueError, match="finite"):
        obstacle_map.update(np.zeros((240, 320), np.uint16), math.nan, 0.0, 1.0)
    with pytest.raises(ValueError, match="finite"):
        obstacle_map.predict((math.inf, 0.0, 0.0), 0.0, 0.03)
    from occupancy.avoidance import Avoidance, OperatorCommand
    with pytest.raises(ValueError, match="finite"):
        Avoidance(obstacle_map).step(OperatorCommand((math.nan, 0.0, 0.0), 0.0), 0.03)


def test_memory_closer_than_the_camera_can_see_does_not_fade_in_any_direction():
    obstacle_map = ObstacleMap()
    index = obstacle_map.region.index_of
    near = index(np.array([0.55, 0.0, 0.0]))  # ahead, closer than the camera can see
    beside = index(np.array([0.0, 0.55, 0.0]))  # as close, where the camera does not look at all
    above = index(np.array([-0.3, -0.4, -1.0]))  # behind, a metre over the body
    far = index(np.array([2.0, 0.0, 0.0]))
    for cell in (near, beside, above, far):
        obstacle_map.prob[cell] = 0.99
    for _ in range(300):  # 10 s
        obstacle_map.predict((0.0, 0.0, 0.0), 0.0, 1 / 30)
    for cell in (near, beside, above):
        assert obstacle_map.prob[cell] == pytest.approx(0.99)
    assert obstacle_map.prob[far] < 0.3  # drift would carry it off


def test_state_stays_well_under_two_megabytes():
    obstacle_map = ObstacleMap()
    assert obstacle_map.prob.nbytes <= 512 * 1024  # the obstacle state itself: 108,000 float32
    assert obstacle_map.nbytes < 2 * 1024 * 1024  # with knowledge, the double buffer and the per-bin scratch
    assert obstacle_map.frame_scratch_nbytes < 512 * 1024
