import math

import pytest
import torch

from oasis_modules.synthetic import (
    fitted_absrel,
    hdl64_elevations,
    indoor_scene,
    simulate_lidar,
    simulate_relative_depth,
    street_scene,
    uniform_samples,
)
from oasis_modules.synthetic.raycast import Box, Cylinder, Material, Plane, camera_rays, cast


def test_raycast_matches_analytic_depths():
    k = torch.tensor([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    rays = camera_rays(k, 48, 64)
    m = Material((0.5, 0.5, 0.5))
    prims = [Plane((0, 1, 0), 1.5, m), Box((-0.5, -0.5, 4.0), (0.5, 0.5, 5.0), m), Cylinder(2.0, 8.0, 0.3, -3, 1.5, m)]
    hits = cast(torch.zeros(3), rays, prims)
    v = torch.arange(48).view(-1, 1).float().expand(48, 64)
    road = hits.index == 0
    torch.testing.assert_close(hits.t[road], (100.0 * 1.5 / (v - 24))[road])  # depth of the plane y = 1.5
    box = hits.index == 1
    assert box[24, 32] and abs(float(hits.t[24, 32]) - 4.0) < 1e-5  # front face at z = 4
    cyl = hits.index == 2
    assert bool(cyl.any())
    p = hits.points[cyl]
    r = ((p[:, 0] - 2.0) ** 2 + (p[:, 2] - 8.0) ** 2).sqrt()
    torch.testing.assert_close(r, torch.full_like(r, 0.3), atol=1e-4, rtol=0)
    assert not bool(((hits.index == -1) & (v > 24)).any())  # below the horizon every ray meets the road


@pytest.mark.parametrize("make", [street_scene, indoor_scene])
def test_scenes_are_seeded_and_plausible(make):
    a, b, c = make(3, 96, 160), make(3, 96, 160), make(4, 96, 160)
    assert torch.equal(a.image, b.image) and torch.equal(a.depth, b.depth)
    assert not torch.equal(a.depth, c.depth)
    assert a.image.min() >= 0 and a.image.max() <= 1 and a.image.std() > 0.05
    valid = a.depth > 0
    if make is street_scene:
        assert 0 < float(valid.float().mean()) < 1  # some sky
        assert float(a.depth[valid].min()) > 1.0 and float(a.depth.max()) <= 95
    else:
        assert bool(valid.all()) and float(a.depth.max()) <= 12
    assert a.intrinsics.shape == (3, 3)


def test_kitti_intrinsics_at_the_cropped_size():
    s = street_scene(0, 352, 1216)
    assert abs(float(s.intrinsics[0, 0]) - 721.5377) < 1e-3 and abs(float(s.intrinsics[0, 2]) - 596.5593) < 1e-3


def test_hdl64_elevations():
    e = hdl64_elevations(64)
    assert e.shape == (64,) and abs(float(e[0]) - 2.0) < 1e-9 and abs(float(e[-1]) + 24.33) < 1e-9
    assert torch.equal(hdl64_elevations(16), e[::4])
    with pytest.raises(ValueError, match="beams must be 64, 32 or 16, got 8"):
        hdl64_elevations(8)


def test_lidar_density_rows_and_beam_thinning():
    scene = street_scene(1)
    dens = {b: float((simulate_lidar(scene, b) > 0).float().mean()) for b in (64, 32, 16)}
    assert 0.03 < dens[64] < 0.06  # KITTI's velodyne_raw covers 4-6 % of the 1216x352 crop
    assert 0.4 < dens[32] / dens[64] < 0.6 and 0.2 < dens[16] / dens[64] < 0.3
    rows = (simulate_lidar(scene) > 0)[0, 0].any(1).nonzero().flatten()
    assert int(rows.min()) > 60  # nothing in the upper part of the image, as on KITTI


def test_parallax_makes_bleeding_and_a_centred_sensor_does_not():
    scene = street_scene(2)

    def bleeding(offset):
        sp = simulate_lidar(scene, range_noise=0.0, dropout=0.0, offset=offset)
        m = sp > 0
        return float(((sp - scene.depth).abs() > 1.0)[m].float().mean())

    assert bleeding((0.0, -0.08, -0.27)) > 2 * bleeding((0.0, 0.0, 0.0))
    assert bleeding((0.0, 0.0, 0.0)) < 0.01


def test_lidar_noise_and_dropout():
    scene = street_scene(0, 176, 608)
    clean = simulate_lidar(scene, range_noise=0.0, dropout=0.0, offset=(0.0, 0.0, 0.0))
    noisy = simulate_lidar(scene, range_noise=0.05, dropout=0.5, offset=(0.0, 0.0, 0.0), seed=1)
    both = (clean > 0) & (noisy > 0)
    assert 0.35 < float((noisy > 0).sum() / (clean > 0).sum()) < 0.65
    diff = (noisy - clean)[both]
    assert 0.02 < float(diff.std()) < 0.1


def test_uniform_samples():
    d = indoor_scene(0, 60, 80).depth
    s = uniform_samples(d, n=100, seed=3)
    m = s > 0
    assert int(m.sum()) == 100 and torch.equal(s[m], d[m])
    assert torch.equal(s, uniform_samples(d, n=100, seed=3)) and not torch.equal(s, uniform_samples(d, n=100, seed=4))


def test_surrogate_strength_zero_is_an_exact_affine_disparity():
    scene = indoor_scene(1)
    rel = simulate_relative_depth(scene.depth, strength=0.0, seed=5)
    assert fitted_absrel(rel, scene.depth) < 1e-4


def test_surrogate_default_is_calibrated_to_absrel_008():
    scenes = [street_scene(s) for s in (0, 1)] + [indoor_scene(s) for s in (0, 1)]
    vals = [fitted_absrel(simulate_relative_depth(s.depth, seed=s.seed), s.depth, d_max=80.0) for s in scenes]
    assert 0.06 < sum(vals) / len(vals) < 0.10, vals
    weaker = [fitted_absrel(simulate_relative_depth(s.depth, 0.5, seed=s.seed), s.depth, 80.0) for s in scenes]
    assert sum(weaker) < sum(vals)


def test_surrogate_loses_thin_structures_and_blurs_edges():
    depth = torch.full((1, 1, 64, 64), 20.0)
    depth[..., :, 30:32] = 5.0  # a 2-pixel pole in front of a far wall
    depth[..., 40:, :] = 4.0  # a step edge
    rel = simulate_relative_depth(depth, seed=0)
    a, _, _ = torch.linalg.lstsq(
        torch.stack([1 / depth.flatten(), torch.ones(64 * 64)], 1), rel.flatten().unsqueeze(1)
    )[0].flatten().tolist() + [0]
    pole_contrast = float(rel[0, 0, 10, 30] - rel[0, 0, 10, 10])
    assert pole_contrast < 0.2 * a * (1 / 5 - 1 / 20)  # the pole is mostly gone
    assert float(rel[0, 0, 38, 20]) > float(rel[0, 0, 30, 20]) * 1.01  # the edge is smeared upwards


def test_surrogate_is_seeded_and_validates():
    d = street_scene(0, 96, 320).depth
    assert torch.equal(simulate_relative_depth(d, seed=1), simulate_relative_depth(d, seed=1))
    assert not torch.equal(simulate_relative_depth(d, seed=1), simulate_relative_depth(d, seed=2))
    assert bool((simulate_relative_depth(d)[d == 0] >= 0).all())
    with pytest.raises(ValueError, match="strength must be >= 0"):
        simulate_relative_depth(d, strength=-1)
    with pytest.raises(ValueError, match=r"depth must have shape \(B, 1, H, W\)"):
        simulate_relative_depth(d[0])
    assert math.isfinite(fitted_absrel(simulate_relative_depth(d), d, 80.0))


def test_surrogate_relative_map_is_the_recipe_and_leak_free_by_default():
    from oasis_modules.baselines import laplace_fill
    from oasis_modules.synthetic import surrogate_relative_map

    scene = street_scene(2, 64, 224)
    depth = scene.depth
    sparse = uniform_samples(depth, n=400, seed=1)
    rel = surrogate_relative_map(sparse, 1.0, 3)
    assert torch.equal(rel, simulate_relative_depth(laplace_fill(sparse), 1.0, seed=3))  # the documented recipe
    assert rel.shape == depth.shape and rel.dtype == torch.float32 and bool((rel >= 0).all())
    assert torch.equal(surrogate_relative_map(sparse.double(), 1.0, 3), rel)
    # the oracle is the same recipe on the ground truth (dense here, so the sparse input adds nothing)
    oracle = surrogate_relative_map(sparse, 1.0, 3, source="gt", gt=depth)
    assert torch.equal(oracle, simulate_relative_depth(laplace_fill(depth), 1.0, seed=3))
    # ... and it changes with the ground truth off the sparse points, where the default cannot (it never sees gt)
    other = torch.where(sparse > 0, depth, depth * 1.5)
    assert not torch.allclose(surrogate_relative_map(sparse, 1.0, 3, source="gt", gt=other), oracle)
    # the oracle carries the scene's structure, the leak-free map only that of the harmonic fill of 400 points
    absrel_oracle = fitted_absrel(oracle, depth, 80.0)
    absrel_sparse = fitted_absrel(rel, depth, 80.0)
    assert absrel_oracle < 0.8 * absrel_sparse, (absrel_oracle, absrel_sparse)


def test_surrogate_relative_map_oracle_falls_back_to_sparse_where_gt_is_missing():
    from oasis_modules.baselines import laplace_fill
    from oasis_modules.synthetic import surrogate_relative_map

    depth = torch.linspace(2, 20, 32 * 48).view(1, 1, 32, 48)
    sparse = torch.zeros_like(depth)
    sparse[..., ::3, ::3] = depth[..., ::3, ::3]
    gt = torch.where(torch.arange(48).view(1, 1, 1, 48) % 5 == 0, depth + 0.5, torch.zeros_like(depth))
    union = torch.where(gt > 0, gt, sparse)
    got = surrogate_relative_map(sparse, 0.5, 7, source="gt", gt=gt)
    assert torch.equal(got, simulate_relative_depth(laplace_fill(union), 0.5, seed=7))


def test_surrogate_relative_map_validates():
    from oasis_modules.synthetic import SURROGATE_SOURCES, surrogate_relative_map

    assert SURROGATE_SOURCES == ("sparse", "gt")
    d = torch.rand(2, 1, 16, 20) + 1
    s = uniform_samples(d, 30, seed=0)
    with pytest.raises(ValueError, match="gt is only read with source='gt'"):
        surrogate_relative_map(s, gt=d)
    with pytest.raises(ValueError, match="needs the ground truth"):
        surrogate_relative_map(s, source="gt")
    with pytest.raises(ValueError, match="source must be 'sparse'"):
        surrogate_relative_map(s, source="lidar")
    with pytest.raises(ValueError, match="strength must be a non-negative finite number"):
        surrogate_relative_map(s, -0.5)
    with pytest.raises(ValueError, match="strength must be a non-negative finite number"):
        surrogate_relative_map(s, float("nan"))
    with pytest.raises(ValueError, match="seed must be an integer >= 0"):
        surrogate_relative_map(s, 1.0, 1.5)
    with pytest.raises(ValueError, match=r"sparse must have shape \(B, 1, H, W\)"):
        surrogate_relative_map(s[0])
    with pytest.raises(TypeError, match="sparse must be a floating point tensor"):
        surrogate_relative_map((s * 10).long())
    with pytest.raises(ValueError, match="gt must have the same shape as sparse"):
        surrogate_relative_map(s, source="gt", gt=d[:1])
    empty = s.clone()
    empty[1] = 0
    with pytest.raises(ValueError, match=r"sample\(s\) \[1\] have none"):
        surrogate_relative_map(empty)
    with pytest.raises(ValueError, match=r"sample\(s\) \[1\] have none"):
        surrogate_relative_map(empty, source="gt", gt=torch.zeros_like(d))


def test_leak_free_surrogate_at_strength_zero_makes_the_prior_the_laplace_fill():
    # the leak-free map holds no information the sparse input lacks: undistorted, the prior it guides is the harmonic
    # fill exactly; any difference at strength > 0 comes from the surrogate's distortions, not from structure
    from oasis_modules import PoissonPrior
    from oasis_modules.baselines import laplace_fill
    from oasis_modules.synthetic import surrogate_relative_map

    depth = indoor_scene(3, 48, 64).depth
    sparse = uniform_samples(depth, n=150, seed=2)
    prior = PoissonPrior(d_max=10.0)
    fill = laplace_fill(sparse)
    torch.testing.assert_close(prior(surrogate_relative_map(sparse, 0.0, 4), sparse), fill, rtol=1e-4, atol=1e-4)
    assert not torch.allclose(prior(surrogate_relative_map(sparse, 1.0, 4), sparse), fill, rtol=1e-2, atol=1e-2)
