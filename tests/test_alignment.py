import numpy as np
import pytest
import torch
from _host_reads import HOST_READS, OpNames
from _scenes import smooth_depth, uniform_points

from oasis_modules import MIN_DEPTH, _align, _policy, align_scale_shift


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


def test_constant_relative_map_is_refused_or_gives_a_constant_fit(monkeypatch):
    depth, mask = _scene(b=1)
    sparse = torch.where(mask, depth, torch.zeros_like(depth))
    # a map without variation carries no depth: the default path says so (issue 13), naming the sample
    with pytest.raises(ValueError, match=r"relative is constant over the anchors of sample\(s\) \[0\]"):
        align_scale_shift(torch.ones_like(depth), sparse, space="depth", robust=False)
    with pytest.raises(ValueError, match="relative is constant"):
        align_scale_shift(torch.full_like(depth, 1e20), sparse, sync_free=True)
    # where no host read may run, the sync-free path fits the constant (the mean anchor), never a NaN
    monkeypatch.setattr(_policy, "host_reads_allowed", lambda device: False)
    metric, scale, _ = align_scale_shift(torch.ones_like(depth), sparse, space="depth", robust=False, sync_free=True)
    assert scale.item() == 0.0
    torch.testing.assert_close(metric, torch.full_like(depth, float(sparse[mask].mean())))


@pytest.mark.parametrize("factor", [1e19, 1e-30, 3e-4, 1.0])
def test_any_finite_scale_of_the_relative_map_aligns_alike(factor):
    depth, mask = _scene(b=1)
    sparse = torch.where(mask, depth, torch.zeros_like(depth))
    ref = align_scale_shift(1 / depth, sparse, d_max=80.0)[0]
    got, scale, shift = align_scale_shift(factor / depth, sparse, d_max=80.0)
    torch.testing.assert_close(got, ref, rtol=2e-5, atol=1e-5)
    torch.testing.assert_close(scale * (factor / depth) + shift, 1 / ref, rtol=2e-5, atol=1e-6)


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


def _outlier_inputs():
    rel, sparse, mask = _grad_inputs()
    with torch.no_grad():
        sparse[0, 0, 2, 2] *= 3  # an outlier: the robust weights are far from uniform
    return rel, sparse, mask


@pytest.mark.parametrize("space", ["disparity", "depth"])
def test_gradcheck_robust(space):
    rel, sparse, mask = _outlier_inputs()
    assert torch.autograd.gradcheck(lambda r, s: align_scale_shift(r, s, mask, space=space, robust=True), (rel, sparse))


def _upstream_problem(space, seed=0, h=12, w=16, n=30, n_outliers=4):
    """A float64 conv producing the relative map, ~30 anchors (a few of them outliers) and a fixed loss weighting."""
    g = torch.Generator().manual_seed(seed)
    depth = smooth_depth(h, w, seed, torch.float64)
    truth = 1 / depth if space == "disparity" else depth
    image = truth + 0.05 * truth.mean() * torch.randn(depth.shape, generator=g, dtype=torch.float64)
    mask = uniform_points(h, w, n, seed)
    sparse = torch.where(mask, depth * (1 + 0.01 * torch.randn(depth.shape, generator=g, dtype=torch.float64)), 0)
    outlier = torch.zeros(h * w, dtype=torch.bool)
    outlier[mask.flatten().nonzero().flatten()[:n_outliers]] = True
    sparse = torch.where(outlier.view(mask.shape), 2.5 * sparse + 3, sparse)  # background bleeding through
    conv = torch.nn.Conv2d(1, 1, 3, padding=1).double()
    with torch.no_grad():
        conv.weight.copy_(0.2 * torch.randn(conv.weight.shape, generator=g, dtype=torch.float64))
        conv.weight[0, 0, 1, 1] += 1.0
        conv.bias.fill_(0.1 * float(truth.mean()))
    loss_weights = torch.rand(depth.shape, generator=g, dtype=torch.float64)

    def loss(robust):
        metric, _, _ = align_scale_shift(conv(image), sparse, mask, space=space, robust=robust)
        return (metric * loss_weights).sum()

    return conv.weight, loss


def _autograd_and_finite_differences(weight, loss, robust, step=1e-6):
    weight.grad = None
    loss(robust).backward()
    numeric = torch.zeros(weight.numel(), dtype=torch.float64)
    with torch.no_grad():
        flat = weight.view(-1)
        for i in range(flat.numel()):
            value = float(flat[i])
            flat[i] = value + step
            up = loss(robust)
            flat[i] = value - step
            down = loss(robust)
            flat[i] = value
            numeric[i] = (up - down) / (2 * step)
    return weight.grad.flatten().clone(), numeric


def _relative_error(got, want):
    return float((got - want).norm() / want.norm())


@pytest.mark.parametrize("space", ["disparity", "depth"])
@pytest.mark.parametrize("robust", [False, True])
def test_upstream_gradient_matches_finite_differences(space, robust):
    # the gradient reaching an upstream network is that of the function computed, also through the robust IRLS
    weight, loss = _upstream_problem(space)
    analytic, numeric = _autograd_and_finite_differences(weight, loss, robust)
    assert _relative_error(analytic, numeric) < 1e-6


@pytest.mark.parametrize("space", ["disparity", "depth"])
def test_finite_difference_check_catches_constant_robust_weights(space, monkeypatch):
    # the old gradient (IRLS weights held constant in the final fit) fails the check above by far: it has teeth
    weight, loss = _upstream_problem(space)
    _, numeric = _autograd_and_finite_differences(weight, loss, True)
    robust_weights = _align._robust_weights
    monkeypatch.setattr(_align, "_robust_weights", lambda *args: robust_weights(*args).detach())
    constant_weights, numeric_again = _autograd_and_finite_differences(weight, loss, True)
    torch.testing.assert_close(numeric_again, numeric, rtol=0, atol=0)  # the same function
    assert _relative_error(constant_weights, numeric) > 0.05


def _street_frame(space, h, w, rows, cols, outliers=0.05, seed=0):
    """A road-like depth field, anchors on the grid ``rows x cols`` with 1 % noise and ``outliers`` of them pushed far
    back (background bleeding through), a relative map affine to the truth in ``space`` plus noise, a loss weighting
    and a smooth direction in which to perturb the relative map; all float64."""
    g = torch.Generator().manual_seed(seed)
    yy, xx = torch.meshgrid(
        torch.linspace(0, 1, h, dtype=torch.float64), torch.linspace(0, 1, w, dtype=torch.float64), indexing="ij"
    )
    depth = (5 + 40 * (1 - yy) ** 2 + 3 * torch.sin(7 * xx)).view(1, 1, h, w)
    sparse = torch.zeros_like(depth)
    grid = depth[..., rows, cols]
    sparse[..., rows, cols] = grid * (1 + 0.01 * torch.randn(grid.shape, generator=g, dtype=torch.float64))
    far = (sparse > 0) & (torch.rand(sparse.shape, generator=g) < outliers)
    sparse = torch.where(far, 2 * sparse + 5, sparse)
    truth = 2 / depth + 0.1 if space == "disparity" else 0.5 * depth + 1
    relative = truth + 0.005 * truth.mean() * torch.randn(depth.shape, generator=g, dtype=torch.float64)
    loss_weights = torch.rand(depth.shape, generator=g, dtype=torch.float64)
    direction = (torch.sin(3 * xx + 2 * yy) + 0.5 * torch.cos(11 * xx - 5 * yy)).view(1, 1, h, w)
    return relative, sparse, loss_weights, direction


def _street_loss(relative, sparse, loss_weights, space):
    metric, _, _ = align_scale_shift(relative, sparse.to(relative.dtype), space=space, d_max=80.0)
    return (metric.double() * loss_weights).sum()


def _street_gradient(relative, sparse, loss_weights, space, dtype=torch.float64):
    rel = relative.to(dtype, copy=True).requires_grad_()
    _street_loss(rel, sparse, loss_weights, space).backward()
    return rel.grad.double()


def _realistic_gradient_checks(space, monkeypatch):
    """On 96x320 with 3531 anchors (1 % noise, 5 % outliers): the relative error of central differences at a step of
    1e-6 against autograd, and the norm ratio and relative difference of the gradient to the converged one."""
    relative, sparse, loss_weights, direction = _street_frame(space, 96, 320, slice(30, None, 2), slice(None, None, 3))
    assert int((sparse > 0).sum()) == 3531
    gradient = _street_gradient(relative, sparse, loss_weights, space)
    autograd = float((gradient * direction).sum())
    step = 1e-6 * float(relative.abs().mean())
    with torch.no_grad():
        up = _street_loss(relative + step * direction, sparse, loss_weights, space)
        down = _street_loss(relative - step * direction, sparse, loss_weights, space)
    finite_difference_error = abs(float(up - down) / (2 * step) - autograd) / abs(autograd)
    with monkeypatch.context() as patch:
        patch.setattr(_align, "_ROBUST_STEPS", _align._L1_STEPS + 200)  # Cauchy steps to convergence
        converged = _street_gradient(relative, sparse, loss_weights, space)
    return finite_difference_error, float(gradient.norm() / converged.norm()), _relative_error(gradient, converged)


@pytest.mark.parametrize("space", ["disparity", "depth"])
def test_robust_gradient_at_realistic_scale_is_smooth_and_close_to_the_converged_one(space, monkeypatch):
    # the twelve unrolled steps are a smooth function of the relative map and their gradient is that of the robust fit
    # run to convergence; measured: finite differences off by 6e-7 (disparity) and 3e-9 (depth), norm ratios 1.000,
    # differences 1.1e-2 and 3e-4 of the norm
    finite_difference_error, norm_ratio, difference = _realistic_gradient_checks(space, monkeypatch)
    assert finite_difference_error < 1e-4
    assert 1 / 3 < norm_ratio < 3
    assert difference < 0.05


@pytest.mark.parametrize("space", ["disparity", "depth"])
def test_realistic_gradient_checks_catch_the_unfloored_iteration(space, monkeypatch):
    # without the floor of the L1 weights and with the exact median (the iteration before), finite differences were
    # off by 1.3 (disparity) and 1.8e-2 (depth), and the gradient differed from the converged one by 3.3 and 0.41 of
    # its norm
    monkeypatch.setattr(_align, "_L1_FLOOR", 0.0)
    monkeypatch.setattr(_align, "_MEDIAN_NEWTON_STEPS", 0)
    finite_difference_error, _, difference = _realistic_gradient_checks(space, monkeypatch)
    assert finite_difference_error > 1e-3
    assert difference > 0.2


@pytest.mark.parametrize("space", ["disparity", "depth"])
@pytest.mark.parametrize(("size", "grid"), [((96, 320), (30, 2, 3)), ((352, 1216), (120, 4, 3))], ids=["3531", "23548"])
def test_robust_gradient_in_float32_matches_float64(space, size, grid):
    # measured relative differences: 2e-5 (disparity) and 4e-6 (depth) on 3531 anchors, 5e-5 and 1.4e-5 on 23,548 (a
    # KITTI frame). Before (no floor of the L1 weights, exact median): 7 and 10, 1.0 and 7.8. With the floor but the
    # exact median: 1.3 on the KITTI frame in disparity space, float32 rounding moving the median to another anchor,
    # which received most of the gradient
    first_row, row_step, col_step = grid
    relative, sparse, loss_weights, _ = _street_frame(
        space, *size, slice(first_row, None, row_step), slice(None, None, col_step)
    )
    in_float64 = _street_gradient(relative, sparse, loss_weights, space)
    in_float32 = _street_gradient(relative, sparse, loss_weights, space, torch.float32)
    assert _relative_error(in_float32, in_float64) < 2e-3


@pytest.mark.parametrize("robust", [False, True])
def test_tracking_gradients_does_not_change_the_values(robust):
    depth, mask = _scene()
    g = torch.Generator().manual_seed(3)
    sparse = torch.where(mask, depth * (1 + 0.05 * torch.randn(depth.shape, generator=g, dtype=depth.dtype)), 0)
    rel = 1 / depth + 0.01 * torch.randn(depth.shape, generator=g, dtype=depth.dtype)
    with torch.no_grad():
        expected = align_scale_shift(rel, sparse, robust=robust)
    tracked = align_scale_shift(rel.clone().requires_grad_(), sparse.clone().requires_grad_(), robust=robust)
    for want, got in zip(expected, tracked, strict=True):
        assert torch.equal(got.detach(), want)


def test_constant_relative_map_has_a_finite_robust_gradient():
    depth, mask = _scene(b=1)
    sparse = torch.where(mask, depth, torch.zeros_like(depth))
    # the sync-free path where no host read is allowed (the default path refuses a constant map)

    for value in (1.0, 0.1):  # 0.1: the mean of the anchors' values is not exactly 0.1 in floating point
        rel = torch.full_like(depth, value).requires_grad_()
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(_policy, "host_reads_allowed", lambda device: False)
            metric, scale, _ = align_scale_shift(rel, sparse, robust=True, sync_free=True)
        metric.sum().backward()
        assert scale.item() == 0.0 and torch.equal(rel.grad, torch.zeros_like(rel))


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32])
def test_low_precision_inputs_return_float32(dtype):
    # the package's output-dtype policy (issue 14): at least float32, as the head and the refiner
    depth, mask = _scene(b=1)
    sparse = torch.where(mask, depth, torch.zeros_like(depth))
    metric, scale, shift = align_scale_shift((1 / depth).to(dtype), sparse.to(dtype))
    assert metric.dtype == scale.dtype == shift.dtype == torch.float32
    assert ((metric.double() - depth).abs() / depth).max() < 0.05


def test_bad_inputs():
    x = torch.rand(1, 1, 6, 6) + 1
    with pytest.raises(ValueError, match="space must be one of"):
        align_scale_shift(x, x, space="log")
    with pytest.raises(ValueError, match="d_max must be None or a finite number above 0.001, got -1"):
        align_scale_shift(x, x, d_max=-1)
    with pytest.raises(ValueError, match=r"relative has shape \(1, 1, 6, 6\), sparse has shape \(1, 1, 6, 5\)"):
        align_scale_shift(x, x[..., :5])
    bad = x.clone()
    bad[0, 0, 0, 0] = float("inf")
    with pytest.raises(ValueError, match="relative must be finite everywhere"):
        align_scale_shift(bad, x)
    # a mask cannot make a negative value an anchor (issue 13): nothing is left to fit
    with pytest.raises(ValueError, match=r"at least 2 anchors per sample; sample\(s\) \[0\] have \[0\]"):
        align_scale_shift(x, -x, torch.ones(1, 1, 6, 6, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"relative must have shape \(B, 1, H, W\)"):
        align_scale_shift(x[0], x)


# ------------------------------------------------------------------------------------------- sync-free path
def _outlier_scene(dtype=torch.float64):
    """Three samples with different anchor counts, noise and 10 % outliers, so the robust steps matter."""
    depth, mask = _scene(b=3, dtype=dtype)
    mask[1, :, :10] = False
    mask[2, :, :20] = False
    g = torch.Generator().manual_seed(3)
    noisy = depth * (1 + 0.01 * torch.randn(depth.shape, generator=g, dtype=dtype))
    outlier = torch.rand(depth.shape, generator=g) < 0.1
    sparse = torch.where(mask, torch.where(outlier, 3 * noisy, noisy), torch.zeros_like(depth))
    rel = (1 / depth - SHIFTS.view(-1, 1, 1, 1).to(dtype)) / SCALES.view(-1, 1, 1, 1).to(dtype)
    return rel, sparse


@pytest.mark.parametrize("space", ["disparity", "depth"])
@pytest.mark.parametrize("robust", [False, True])
@pytest.mark.parametrize(("dtype", "rtol"), [(torch.float32, 1e-3), (torch.float64, 1e-10)])
def test_sync_free_equals_default_path(space, robust, dtype, rtol):
    rel, sparse = _outlier_scene(dtype)
    counts = (sparse > 0).flatten(1).sum(1).tolist()
    assert len(set(counts)) == 3
    want = align_scale_shift(rel, sparse, space=space, robust=robust, d_max=80.0)
    got = align_scale_shift(rel, sparse, space=space, robust=robust, d_max=80.0, sync_free=True)
    for a, b in zip(got, want, strict=True):  # the same arithmetic up to the order of the sums
        torch.testing.assert_close(a, b, rtol=rtol, atol=0)


def test_sync_free_gradient_equals_default_path():
    rel, sparse = _outlier_scene()
    weight = torch.randn(rel.shape, generator=torch.Generator().manual_seed(0), dtype=rel.dtype)
    grads = []
    for sync_free in (False, True):
        r, s = rel.clone().requires_grad_(), sparse.clone().requires_grad_()
        metric, scale, shift = align_scale_shift(r, s, sync_free=sync_free)
        ((metric * weight).sum() + scale.sum() + shift.sum()).backward()
        grads.append((r.grad, s.grad))
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(b, a, rtol=1e-9, atol=1e-12)


def test_sync_free_reads_nothing_on_the_host(monkeypatch):
    rel, sparse = _outlier_scene(torch.float32)
    rel.requires_grad_()
    with OpNames() as default:
        align_scale_shift(rel, sparse)[0].sum().backward()
    assert default.ops & HOST_READS  # the recorder sees the default path's reads
    monkeypatch.setattr(_policy, "host_reads_allowed", lambda device: False)  # as while compiling / capturing
    with OpNames() as free:
        align_scale_shift(rel, sparse, sync_free=True)[0].sum().backward()
    assert not free.ops & HOST_READS


def test_sync_free_keeps_the_error_contract(monkeypatch):
    depth, mask = _scene(b=3)
    sparse = torch.where(mask, depth, torch.zeros_like(depth))
    few = sparse.clone()
    few[1] = 0
    few[1, 0, 3, 3] = 2.0
    with pytest.raises(ValueError, match=r"at least 2 anchors per sample; sample\(s\) \[1\] have \[1\]"):
        align_scale_shift(1 / depth, few, sync_free=True)
    bad = depth.clone()
    bad[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="relative must be finite everywhere, but it holds 1 NaN"):
        align_scale_shift(bad, sparse, sync_free=True)
    negative = sparse.clone()
    negative[0, 0, :1, :2] = -1.0  # under the mask, but missing all the same: the same fit as without them
    got = align_scale_shift(depth, negative, mask | (negative < 0), sync_free=True)[0]
    torch.testing.assert_close(got, align_scale_shift(depth, negative, mask & (negative > 0), sync_free=True)[0])
    with pytest.raises(ValueError, match="sparse must be finite where mask is True, but 1 masked value"):
        align_scale_shift(depth, bad, mask | ~torch.isfinite(bad), sync_free=True)
    # where no host read is allowed, a sample without 2 anchors comes out NaN, never a silent number
    monkeypatch.setattr(_policy, "host_reads_allowed", lambda device: False)
    metric, scale, _ = align_scale_shift(1 / depth, torch.where(torch.arange(3).view(3, 1, 1, 1) == 1, 0, few),
                                         sync_free=True)  # fmt: skip
    assert torch.isfinite(metric[[0, 2]]).all() and torch.isnan(metric[1]).all() and torch.isnan(scale[1])


@pytest.mark.parametrize("sync_free", [False, True])
@pytest.mark.parametrize("factor", [1e-37, 1e-40, 1e38])
def test_a_float32_map_whose_range_is_below_the_smallest_normal_aligns_like_the_unscaled_one(factor, sync_free):
    # the half-range of 1e-37 / depth over the anchors is below float32's smallest normal (1.2e-38); 1e-40 is
    # subnormal: both were silently fitted as constants (0.7 m off); 1e38 / depth is near float32's largest value
    depth, mask = _scene(b=2, dtype=torch.float32)
    depth = 2.0 + depth / depth.amax()  # 2 to 3 m: a half-range of 1/12 of the map's largest value
    sparse = torch.where(mask, depth, torch.zeros_like(depth))
    ref = align_scale_shift(1 / depth, sparse, d_max=10.0, sync_free=sync_free)[0]
    got = align_scale_shift(factor / depth, sparse, d_max=10.0, sync_free=sync_free)[0]
    # a subnormal map holds fewer bits: 1e-40 keeps 17 of float32's 24
    torch.testing.assert_close(got, ref, rtol=1e-5 if factor > 1e-38 else 1e-4, atol=0)


def test_a_constant_subnormal_map_is_still_refused_with_its_value():
    depth, mask = _scene(b=1, dtype=torch.float32)
    sparse = torch.where(mask, depth, torch.zeros_like(depth))
    for sync_free in (False, True):
        with pytest.raises(ValueError, match=r"relative is constant over the anchors of sample\(s\) \[0\] \(value "
                           r"\[9\.9999\d*e-41\]\)"):  # fmt: skip
            align_scale_shift(torch.full_like(depth, 1e-40), sparse, sync_free=sync_free)


@pytest.mark.parametrize("sync_free", [False, True])
@pytest.mark.parametrize(
    ("edit", "d_max", "why"),
    [
        (lambda s: s * 10, 30.0, r"of 16 nonzero sparse value\(s\): 16 above d_max=30 \(is d_max, or the depth unit"),
        (lambda s: -s, 30.0, r"of 16 nonzero sparse value\(s\): 16 negative"),
        (lambda s: torch.where(s > 0, float("nan"), 0.0), None, r"of 16 nonzero sparse value\(s\): 16 not finite"),
        (lambda s: torch.where(s > 0, 1e-4, 0.0), None, r"of 16 nonzero sparse value\(s\): 16 at or below MIN_DEPTH"),
        (lambda s: torch.zeros_like(s), None, r"sparse holds no nonzero value"),
    ],
)
def test_too_few_anchors_says_how_many_sparse_values_were_rejected_and_why(edit, d_max, why, sync_free):
    depth = 5 + torch.rand(2, 1, 8, 8, generator=torch.Generator().manual_seed(0))  # 5 to 6 m
    sparse = torch.zeros_like(depth)
    sparse[..., ::2, ::2] = depth[..., ::2, ::2]
    sparse[1] = edit(sparse[1])
    with pytest.raises(ValueError, match=r"at least 2 anchors per sample; sample\(s\) \[1\] have \[0\] .*sample 1: "
                       + why):  # fmt: skip
        align_scale_shift(1 / depth, sparse, d_max=d_max, sync_free=sync_free)


def test_too_few_anchors_names_the_values_outside_the_mask():
    depth = 5 + torch.rand(1, 1, 8, 8, generator=torch.Generator().manual_seed(0))
    sparse = torch.zeros_like(depth)
    sparse[..., ::2, ::2] = depth[..., ::2, ::2]
    mask = torch.zeros_like(sparse, dtype=torch.bool)
    mask[0, 0, 0, 0] = True
    with pytest.raises(ValueError, match=r"have \[1\] .*of 16 nonzero sparse value\(s\): 15 outside mask"):
        align_scale_shift(1 / depth, sparse, mask)
