import numpy as np
import pytest
import torch
from _scenes import smooth_depth, uniform_points

from oasis_modules import MIN_DEPTH, align_scale_shift


def _scene(b=3, h=40, w=50, seed=0, dtype=torch.float64):
    depth = torch.cat([smooth_depth(h, w, seed + i, dtype) for i in range(b)])
    mask = torch.cat([uniform_points(h, w, 120, seed + i) for i in range(b)])
    return depth, mask


SCALES = torch.tensor([0.5, 2.0, 7.0], dtype=torch.float64)
SHIFTS = torch.tensor([0.1, -0.02, 0.3], dtype=torch.float64)


@pytest.mark.parametrize("space", ["disparity", "depth"])
@pytest.mark.parametrize("robust", [False, True])
def test_recovers_known_scale_and_shift(space, robust):
    depth, mask = _scene()
    target = 1 / depth if space == "disparity" else depth
    rel = (target - SHIFTS.view(-1, 1, 1, 1)) / SCALES.view(-1, 1, 1, 1)
    sparse = torch.where(mask, depth, torch.zeros_like(depth))
    metric, scale, shift = align_scale_shift(rel, sparse, space=space, robust=robust)
    torch.testing.assert_close(scale, SCALES, rtol=1e-6, atol=1e-9)
    torch.testing.assert_close(shift, SHIFTS, rtol=1e-6, atol=1e-9)
    torch.testing.assert_close(metric, depth, rtol=1e-6, atol=1e-8)


def test_matches_numpy_least_squares():
    depth, mask = _scene(b=1)
    g = torch.Generator().manual_seed(1)
    rel = 1 / depth + 0.01 * torch.randn(depth.shape, generator=g, dtype=depth.dtype)
    sparse = torch.where(mask, depth, torch.zeros_like(depth))
    _, scale, shift = align_scale_shift(rel, sparse, robust=False)
    x = rel[mask].numpy()
    y = 1 / sparse[mask].numpy()
    a, b = np.polyfit(x, y, 1)
    assert abs(scale.item() - a) < 1e-9 and abs(shift.item() - b) < 1e-9


@pytest.mark.parametrize("space", ["disparity", "depth"])
def test_robust_fit_ignores_ten_percent_outliers(space):
    depth, mask = _scene(h=64, w=80)
    g = torch.Generator().manual_seed(2)
    target = 1 / depth if space == "disparity" else depth
    rel = (target - SHIFTS.view(-1, 1, 1, 1)) / SCALES.view(-1, 1, 1, 1)
    sparse = torch.where(mask, depth * (1 + 0.002 * torch.randn(depth.shape, generator=g, dtype=depth.dtype)), 0)
    outlier = mask & (torch.rand(mask.shape, generator=g) < 0.1)
    sparse = torch.where(outlier, sparse * 3 + 5, sparse)  # background bleeding through: much farther
    assert 0.05 < outlier.sum() / mask.sum() < 0.15
    _, scale, shift = align_scale_shift(rel, sparse, space=space, robust=True)
    torch.testing.assert_close(scale, SCALES, rtol=1e-2, atol=0)
    _, scale_ls, _ = align_scale_shift(rel, sparse, space=space, robust=False)
    assert ((scale_ls - SCALES).abs() / SCALES).max() > 5 * ((scale - SCALES).abs() / SCALES).max()


def test_depth_is_kept_in_range():
    depth, mask = _scene(b=1)
    sparse = torch.where(mask, depth, torch.zeros_like(depth))
    rel = 1 / depth
    rel[0, 0, :5] = -1.0  # far beyond infinity after the fit
    rel[0, 0, 5:8] = 100.0  # absurdly close
    metric, _, _ = align_scale_shift(rel, sparse, d_max=15.0)
    assert float(metric.max()) <= 15.0 and float(metric.min()) >= MIN_DEPTH
    metric, _, _ = align_scale_shift(rel, sparse)  # without d_max: ten times the farthest anchor
    assert float(metric.max()) <= 10 * float(sparse.max()) + 1e-9
    rel_d = depth.clone()
    rel_d[0, 0, :3] = -50
    metric, _, _ = align_scale_shift(rel_d, sparse, space="depth", d_max=15.0)
    assert float(metric.min()) >= MIN_DEPTH and float(metric.max()) <= 15.0


def test_fewer_than_two_anchors_names_the_sample():
    depth, mask = _scene(b=3)
    sparse = torch.where(mask, depth, torch.zeros_like(depth))
    sparse[1] = 0
    sparse[1, 0, 3, 3] = 2.0
    with pytest.raises(ValueError, match=r"at least 2 anchors per sample; sample\(s\) \[1\] have \[1\]"):
        align_scale_shift(1 / depth, sparse)


def test_constant_relative_map_gives_a_constant_fit():
    depth, mask = _scene(b=1)
    sparse = torch.where(mask, depth, torch.zeros_like(depth))
    metric, scale, _ = align_scale_shift(torch.ones_like(depth), sparse, space="depth", robust=False)
    assert scale.item() == 0.0
    torch.testing.assert_close(metric, torch.full_like(depth, float(sparse[mask].mean())))


def _grad_inputs():
    g = torch.Generator().manual_seed(0)
    depth = 2 + torch.rand(1, 1, 4, 5, generator=g, dtype=torch.float64)
    mask = torch.zeros_like(depth, dtype=torch.bool)
    mask[0, 0, ::2, ::2] = True
    rel = (1 / depth + 0.05 * torch.rand(depth.shape, generator=g, dtype=depth.dtype)).requires_grad_()
    sparse = torch.where(mask, depth, 0).requires_grad_()
    return rel, sparse, mask


@pytest.mark.parametrize("space", ["disparity", "depth"])
def test_gradcheck_least_squares(space):
    rel, sparse, mask = _grad_inputs()
    assert torch.autograd.gradcheck(
        lambda r, s: align_scale_shift(r, s, mask, space=space, robust=False), (rel, sparse)
    )


def test_robust_gradient_is_that_of_the_final_weighted_fit():
    # the robust weights are constants for autograd: the gradient equals the one of a weighted least-squares fit
    rel, sparse, mask = _grad_inputs()
    metric, _, _ = align_scale_shift(rel, sparse, mask, robust=True)
    metric.sum().backward()
    assert torch.isfinite(rel.grad).all() and torch.isfinite(sparse.grad).all()
    assert rel.grad.abs().sum() > 0 and sparse.grad[mask].abs().sum() > 0
    assert torch.equal(sparse.grad[~mask], torch.zeros_like(sparse.grad[~mask]))


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32])
def test_low_precision_inputs_return_their_dtype(dtype):
    depth, mask = _scene(b=1)
    sparse = torch.where(mask, depth, torch.zeros_like(depth))
    metric, scale, shift = align_scale_shift((1 / depth).to(dtype), sparse.to(dtype))
    assert metric.dtype == scale.dtype == shift.dtype == dtype
    assert ((metric.double() - depth).abs() / depth).max() < 0.05


def test_bad_inputs():
    x = torch.rand(1, 1, 6, 6) + 1
    with pytest.raises(ValueError, match="space must be one of"):
        align_scale_shift(x, x, space="log")
    with pytest.raises(ValueError, match="d_max must be a positive number, got -1"):
        align_scale_shift(x, x, d_max=-1)
    with pytest.raises(ValueError, match=r"relative has shape \(1, 1, 6, 6\), sparse has shape \(1, 1, 6, 5\)"):
        align_scale_shift(x, x[..., :5])
    bad = x.clone()
    bad[0, 0, 0, 0] = float("inf")
    with pytest.raises(ValueError, match="relative must be finite everywhere"):
        align_scale_shift(bad, x)
    with pytest.raises(ValueError, match="sparse must be positive at the anchors in space='disparity'"):
        align_scale_shift(x, -x, torch.ones(1, 1, 6, 6, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"relative must have shape \(B, 1, H, W\)"):
        align_scale_shift(x[0], x)
