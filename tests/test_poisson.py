from collections import Counter

import numpy as np
import pytest
import torch
from _poisson_reference import laplacian_system, poisson_prior_scipy
from _scenes import MASKS, lidar_rows, smooth_depth, uniform_points
from torch.utils._python_dispatch import TorchDispatchMode

from oasis_modules import DEFAULT_MAX_ITER, PoissonInfo, _policy, poisson_prior
from oasis_modules import poisson as poisson_module
from oasis_modules._multigrid import MultigridHierarchy
from oasis_modules.poisson import DEFAULT_SYNC_FREE_ITER

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def _case(mask_name, h=48, w=80, seed=0, dtype=torch.float64):
    """A guide, a sparse map on the given mask pattern (true depth = guide + a smooth offset), and the mask."""
    mask = MASKS[mask_name](h, w)
    truth = smooth_depth(h, w, seed, dtype)
    guide = smooth_depth(h, w, seed + 1, dtype) * 0.8 + 1.0
    sparse = torch.where(mask, truth, torch.zeros_like(truth))
    return guide, sparse, mask


# ------------------------------------------------------------------------------------------- exactness
@pytest.mark.parametrize("mask_name", list(MASKS))
def test_matches_scipy_direct_solve_float64(mask_name):
    guide, sparse, _ = _case(mask_name)
    out, info = poisson_prior(guide, sparse, tol=1e-13, return_info=True)
    exact = poisson_prior_scipy(guide, sparse)
    assert out.dtype == torch.float64
    np.testing.assert_allclose(out.numpy(), exact, atol=1e-8, rtol=0)
    assert bool(info.converged.all())
    assert float(info.residual.max()) <= 1e-12


@pytest.mark.parametrize("mask_name", list(MASKS))
def test_matches_scipy_direct_solve_float32(mask_name):
    guide, sparse, _ = _case(mask_name)
    out, info = poisson_prior(guide.float(), sparse.float(), tol=1e-6, return_info=True)
    exact = poisson_prior_scipy(guide, sparse)
    assert out.dtype == torch.float32
    # relative residual 1e-6 on a correction of a few metres: sub-millimetre agreement
    scale = np.abs(exact - guide.numpy()).max()
    assert np.abs(out.double().numpy() - exact).max() <= 1e-4 * max(scale, 1.0)
    assert bool(info.converged.all())


def test_reference_solver_matches_dense_solve():
    # the oracle itself, against a dense numpy solve of the full (unreduced) system
    h, w = 7, 9
    g = torch.Generator().manual_seed(3)
    guide = torch.rand(1, 1, h, w, generator=g, dtype=torch.float64)
    sparse = torch.zeros_like(guide)
    sparse[0, 0, 2, 3], sparse[0, 0, 4, 6], sparse[0, 0, 0, 4] = 2.0, 3.0, 5.0
    n = h * w
    a = np.zeros((n, n))
    rhs = np.zeros(n)
    gnp, snp = guide[0, 0].numpy(), sparse[0, 0].numpy()
    for i in range(h):
        for j in range(w):
            k = i * w + j
            if snp[i, j] > 0:
                a[k, k], rhs[k] = 1.0, snp[i, j]
            elif i in (0, h - 1) or j in (0, w - 1):
                a[k, k], rhs[k] = 1.0, gnp[i, j]
            else:
                a[k, k] = 4.0
                rhs[k] = 4 * gnp[i, j]
                for di, dj in ((0, 1), (0, -1), (1, 0), (-1, 0)):
                    a[k, (i + di) * w + j + dj] = -1.0
                    rhs[k] -= gnp[i + di, j + dj]
    dense = np.linalg.solve(a, rhs).reshape(h, w)
    np.testing.assert_allclose(poisson_prior_scipy(guide, sparse)[0, 0], dense, atol=1e-12)
    np.testing.assert_allclose(poisson_prior(guide, sparse, tol=1e-14)[0, 0].numpy(), dense, atol=1e-10)


def test_laplacian_system_is_symmetric_positive_definite():
    unknown = np.ones((6, 7), dtype=bool)
    unknown[[0, -1], :] = unknown[:, [0, -1]] = False
    unknown[3, 3] = False
    a, index = laplacian_system(unknown)
    dense = a.toarray()
    assert np.allclose(dense, dense.T)
    assert np.linalg.eigvalsh(dense).min() > 0
    assert index[0, 0] == -1 and index[1, 1] == 0


@pytest.mark.parametrize("mask_name", list(MASKS))
def test_anchors_and_border_are_reproduced_exactly(mask_name):
    guide, sparse, mask = _case(mask_name)
    for dt in (torch.float64, torch.float32):
        g, s = guide.to(dt), sparse.to(dt)
        out = poisson_prior(g, s)
        assert torch.equal(out[mask], s[mask])
        border = torch.ones_like(mask)
        border[..., 1:-1, 1:-1] = False
        keep = border & ~mask
        assert torch.equal(out[keep], g[keep])


def test_satisfies_the_equations_at_unknown_pixels():
    guide, sparse, mask = _case("uniform500")
    out = poisson_prior(guide, sparse, tol=1e-13)

    def lap(x):
        return 4 * x[..., 1:-1, 1:-1] - x[..., :-2, 1:-1] - x[..., 2:, 1:-1] - x[..., 1:-1, :-2] - x[..., 1:-1, 2:]

    interior = ~mask[..., 1:-1, 1:-1]
    torch.testing.assert_close(lap(out)[interior], lap(guide)[interior], atol=1e-9, rtol=0)


def test_batch_with_different_masks_equals_per_sample_calls():
    names = list(MASKS)
    cases = [_case(n, seed=i) for i, n in enumerate(names)]
    guide = torch.cat([c[0] for c in cases])
    sparse = torch.cat([c[1] for c in cases])
    out, info = poisson_prior(guide, sparse, tol=1e-12, return_info=True)
    for i, (g, s, _) in enumerate(cases):
        single, single_info = poisson_prior(g, s, tol=1e-12, return_info=True)
        torch.testing.assert_close(out[i : i + 1], single, atol=1e-10, rtol=0)
        assert int(info.iterations[i]) == int(single_info.iterations[0])  # each sample converges on its own


def test_no_anchors_returns_the_guide_and_zero_iterations():
    guide = smooth_depth(10, 12)
    out, info = poisson_prior(guide, torch.zeros_like(guide), return_info=True)
    assert torch.equal(out, guide)
    assert out.data_ptr() != guide.data_ptr()
    assert info.iterations.tolist() == [0] and bool(info.converged.all())


def test_a_sample_without_anchors_inside_a_batch():
    guide, sparse, _ = _case("lidar64")
    guide2 = torch.cat([guide, guide * 0.5])
    sparse2 = torch.cat([sparse, torch.zeros_like(sparse)])
    out, info = poisson_prior(guide2, sparse2, return_info=True)
    assert torch.equal(out[1], guide2[1])
    assert int(info.iterations[1]) == 0 and int(info.iterations[0]) > 0


def test_anchors_everywhere():
    guide = smooth_depth(8, 9)
    sparse = guide * 2
    assert torch.equal(poisson_prior(guide, sparse), sparse)


def test_invalid_sparse_values_are_missing_measurements():
    guide, sparse, mask = _case("uniform500")
    dirty = sparse.clone()
    holes = ~mask & (torch.rand(mask.shape, generator=torch.Generator().manual_seed(0)) < 0.3)
    fill = torch.tensor([0.0, -1.0, float("nan"), float("inf"), -float("inf")], dtype=sparse.dtype)
    dirty[holes] = fill[torch.arange(int(holes.sum())) % 5]
    torch.testing.assert_close(poisson_prior(guide, dirty), poisson_prior(guide, sparse), atol=0, rtol=0)


def test_explicit_mask_selects_among_valid_values():
    guide, sparse, mask = _case("uniform500")
    half = mask & (torch.rand(mask.shape, generator=torch.Generator().manual_seed(0)) < 0.5)
    out = poisson_prior(guide, sparse, half, tol=1e-12)
    torch.testing.assert_close(out[half], sparse[half], atol=0, rtol=0)
    np.testing.assert_allclose(out.numpy(), poisson_prior_scipy(guide, sparse, half), atol=1e-8)
    # a mask cannot make a missing value an anchor: negative values under it stay missing (issue 13)
    shifted = torch.where(half, sparse - 100.0, sparse)
    valid = half & (shifted > 0)
    out = poisson_prior(guide, shifted, half, tol=1e-12)
    np.testing.assert_allclose(out.numpy(), poisson_prior_scipy(guide, shifted, valid), atol=1e-8)


def test_anchor_range_rule_with_d_max():
    guide, sparse, mask = _case("uniform500")
    far = sparse.clone()
    far[mask] = far[mask] * 0 + 500.0  # every anchor beyond d_max: none is a constraint
    torch.testing.assert_close(poisson_prior(guide, far, d_max=80.0), guide)
    tiny = sparse.clone()
    tiny[..., 0, 1] = 1e-30  # below MIN_DEPTH: missing, so it cannot drive the border negative
    torch.testing.assert_close(poisson_prior(guide, tiny), poisson_prior(guide, sparse * (tiny > 1e-3)))


def test_non_contiguous_inputs():
    guide, sparse, _ = _case("lidar64", h=40, w=56)
    g_nc = guide.transpose(-1, -2).contiguous().transpose(-1, -2)
    s_nc = torch.stack([sparse, sparse], dim=-1)[..., 0]
    assert not g_nc.is_contiguous() and not s_nc.is_contiguous()
    torch.testing.assert_close(poisson_prior(g_nc, s_nc), poisson_prior(guide, sparse), atol=0, rtol=0)


def test_inputs_are_not_modified():
    guide, sparse, _ = _case("clustered")
    sparse[0, 0, 5, 5] = float("nan")
    g0, s0 = guide.clone(), sparse.clone()
    poisson_prior(guide, sparse)
    assert torch.equal(guide, g0)
    assert torch.equal(sparse.nan_to_num(), s0.nan_to_num())


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32, torch.float64])
def test_dtypes_and_devices(device, dtype):
    guide, sparse, mask = _case("lidar64", h=32, w=48)
    g, s = guide.to(device, dtype), sparse.to(device, dtype)
    out, info = poisson_prior(g, s, tol=1e-12 if dtype == torch.float64 else 1e-6, return_info=True)
    assert out.dtype == torch.promote_types(dtype, torch.float32) and out.device.type == device
    assert info.iterations.device.type == device
    exact = poisson_prior_scipy(g.double(), s.double())
    err = np.abs(out.double().cpu().numpy() - exact).max()
    limit = {torch.float16: 2e-2, torch.bfloat16: 1.5e-1, torch.float32: 1e-4, torch.float64: 1e-8}[dtype]
    assert err <= limit * float(np.abs(exact).max())


def test_info_and_iteration_cap():
    guide, sparse, _ = _case("single", h=64, w=64)
    out, info = poisson_prior(guide, sparse, max_iter=1, return_info=True)
    assert isinstance(info, PoissonInfo)
    assert info.iterations.tolist() == [1] and info.converged.tolist() == [False]
    assert float(info.residual[0]) > 1e-6
    _, info = poisson_prior(guide, sparse, tol=1e-10, return_info=True)
    assert info.converged.tolist() == [True] and float(info.residual[0]) <= 1e-9
    assert 0 < int(info.iterations[0]) < DEFAULT_MAX_ITER


def test_default_iteration_cap_is_ample_for_large_images():
    # 1024 x 1024 with a single anchor: the slowest pattern for an unpreconditioned solver
    h = w = 1024
    guide = torch.zeros(1, 1, h, w)
    sparse = torch.zeros_like(guide)
    sparse[0, 0, h // 2, w // 2] = 10.0
    _, info = poisson_prior(guide, sparse, return_info=True)
    assert bool(info.converged.all())
    assert int(info.iterations[0]) <= DEFAULT_MAX_ITER // 10


# ------------------------------------------------------------------------------------------- gradients
def test_gradcheck_guide_and_sparse():
    g = torch.Generator().manual_seed(0)
    guide = torch.rand(2, 1, 5, 6, generator=g, dtype=torch.float64, requires_grad=True)
    sparse = torch.zeros(2, 1, 5, 6, dtype=torch.float64)
    sparse[0, 0, 2, 3], sparse[0, 0, 0, 2], sparse[1, 0, 3, 1], sparse[1, 0, 2, 4] = 1.5, 2.0, 0.7, 0.9
    mask = sparse > 0
    sparse.requires_grad_()

    def fn(gd, sp):
        return poisson_prior(gd, sp, mask, tol=1e-13)

    assert torch.autograd.gradcheck(fn, (guide, sparse))
    assert torch.autograd.gradgradcheck(fn, (guide, sparse))


def test_gradient_matches_dense_adjoint():
    guide, sparse, mask = _case("uniform500", h=20, w=24)
    guide.requires_grad_()
    sparse.requires_grad_()
    w = torch.randn_like(guide)
    (poisson_prior(guide, sparse, tol=1e-13) * w).sum().backward()
    # independent: the solution is linear, P = M_g g + M_s s; build both maps column by column with scipy
    n = guide.numel()
    eye = np.eye(n).reshape(n, 1, 1, *guide.shape[-2:])
    mg = np.stack([poisson_prior_scipy(e[0], torch.zeros_like(sparse).detach(), mask).ravel() for e in eye], 1)
    ms = np.stack([poisson_prior_scipy(np.zeros(guide.shape), e[0], mask).ravel() for e in eye], 1)
    wn = w.numpy().ravel()
    np.testing.assert_allclose(guide.grad.numpy().ravel(), mg.T @ wn, atol=1e-8)
    np.testing.assert_allclose(sparse.grad.numpy().ravel(), (ms.T @ wn) * mask.numpy().ravel(), atol=1e-8)


def test_repeated_backward_through_one_solve_is_exact():
    # forward and every backward reuse the solver's work vectors: no state may carry over from one solve to the next
    guide, sparse, mask = _case("lidar64", h=40, w=72)
    guide.requires_grad_()
    out = poisson_prior(guide, sparse, tol=1e-12)
    grads = []
    for seed in (1, 2, 1):
        w = torch.randn(out.shape, generator=torch.Generator().manual_seed(seed), dtype=out.dtype)
        (g,) = torch.autograd.grad((out * w).sum(), guide, retain_graph=True)
        grads.append(g)
    torch.testing.assert_close(grads[2], grads[0], rtol=0, atol=1e-12)
    assert not torch.allclose(grads[1], grads[0])
    # a second forward on the same inputs gives the first one's result
    torch.testing.assert_close(poisson_prior(guide, sparse, tol=1e-12), out, rtol=0, atol=1e-12)


def test_gradient_is_zero_at_missing_sparse_and_finite_with_nan_holes():
    guide, sparse, mask = _case("uniform500", h=24, w=30)
    sparse = sparse.clone()
    sparse[~mask] = float("nan")
    sparse.requires_grad_()
    guide.requires_grad_()
    poisson_prior(guide, sparse).square().sum().backward()
    assert torch.isfinite(sparse.grad).all() and torch.isfinite(guide.grad).all()
    assert torch.equal(sparse.grad[~mask], torch.zeros_like(sparse.grad[~mask]))
    assert sparse.grad[mask].abs().sum() > 0


def test_shift_equivariance_of_gradients():
    # P(g + c, s + c) = P(g, s) + c, so the gradients of sum(P) sum to the pixel count
    guide, sparse, _ = _case("lidar64", h=24, w=30)
    guide.requires_grad_()
    sparse.requires_grad_()
    poisson_prior(guide, sparse, tol=1e-12).sum().backward()
    total = guide.grad.sum() + sparse.grad.sum()
    assert abs(float(total) - guide.numel()) < 1e-6


# ------------------------------------------------------------------------------------------- bad input
def test_bad_ranks_and_channels():
    good = torch.rand(1, 1, 8, 8)
    with pytest.raises(ValueError, match=r"guide must have shape \(B, 1, H, W\), got \(8, 8\)"):
        poisson_prior(good[0, 0], good)
    with pytest.raises(ValueError, match=r"sparse must have shape \(B, 1, H, W\), got \(1, 3, 8, 8\)"):
        poisson_prior(good, good.expand(1, 3, 8, 8))


def test_mismatched_shapes_name_both_arguments():
    with pytest.raises(ValueError, match=r"guide has shape \(1, 1, 8, 8\), sparse has shape \(1, 1, 8, 9\)"):
        poisson_prior(torch.rand(1, 1, 8, 8), torch.rand(1, 1, 8, 9))
    with pytest.raises(ValueError, match=r"mask must have the same shape as sparse"):
        poisson_prior(torch.rand(1, 1, 8, 8), torch.rand(1, 1, 8, 8), torch.ones(1, 1, 8, 7, dtype=torch.bool))


def test_mismatched_devices():
    with pytest.raises(
        ValueError, match=r"sparse must be on the same device as guide: guide is on cpu, sparse is on meta"
    ):
        poisson_prior(torch.rand(1, 1, 8, 8), torch.rand(1, 1, 8, 8, device="meta"))


def test_too_small():
    with pytest.raises(ValueError, match=r"guide must be at least 3x3 pixels.*\(1, 1, 2, 8\)"):
        poisson_prior(torch.rand(1, 1, 2, 8), torch.rand(1, 1, 2, 8))


def test_non_finite_guide():
    guide = torch.rand(1, 1, 8, 8)
    guide[0, 0, 3, 3] = float("nan")
    with pytest.raises(ValueError, match="guide must be finite everywhere, but it holds 1 NaN or infinite"):
        poisson_prior(guide, torch.rand(1, 1, 8, 8))


def test_bad_types_and_options():
    x = torch.rand(1, 1, 8, 8)
    with pytest.raises(TypeError, match="guide must be a floating point tensor, got dtype torch.int64"):
        poisson_prior(torch.ones(1, 1, 8, 8, dtype=torch.long), x)
    with pytest.raises(TypeError, match="sparse must be a torch.Tensor"):
        poisson_prior(x, np.zeros((1, 1, 8, 8)))
    with pytest.raises(TypeError, match="mask must have dtype torch.bool, got torch.float32"):
        poisson_prior(x, x, x)
    with pytest.raises(ValueError, match="tol must be a number in"):
        poisson_prior(x, x, tol=0)
    with pytest.raises(ValueError, match="max_iter must be a positive integer"):
        poisson_prior(x, x, max_iter=0)
    nan_sparse = x.clone()
    nan_sparse[0, 0, 1, 1] = float("nan")
    with pytest.raises(ValueError, match="sparse must be finite where mask is True"):
        poisson_prior(x, nan_sparse, torch.ones(1, 1, 8, 8, dtype=torch.bool))


def test_lidar_pattern_at_kitti_size_converges_fast():
    h, w = 352, 1216
    mask = lidar_rows(h, w)
    guide = smooth_depth(h, w, dtype=torch.float32)
    sparse = torch.where(mask, guide + 1.0, torch.zeros_like(guide))
    _, info = poisson_prior(guide, sparse, return_info=True)
    assert bool(info.converged.all()) and int(info.iterations[0]) <= 20


def test_uniform_points_size_independent_iterations():
    its = []
    for h, w in ((60, 80), (240, 320), (480, 640)):
        mask = uniform_points(h, w, 500)
        guide = smooth_depth(h, w, dtype=torch.float32)
        sparse = torch.where(mask, guide * 1.1, torch.zeros_like(guide))
        its.append(int(poisson_prior(guide, sparse, return_info=True)[1].iterations[0]))
    assert max(its) <= 20, its


@pytest.mark.parametrize("shape", [(3, 3), (3, 41), (37, 3), (5, 7), (33, 65), (4, 300), (129, 17)])
def test_small_odd_and_elongated_images(shape):
    h, w = shape
    g = torch.Generator().manual_seed(h * w)
    guide = torch.rand(2, 1, h, w, generator=g, dtype=torch.float64)
    mask = torch.rand(2, 1, h, w, generator=g) < 0.1
    mask[1] = False
    mask[1, 0, h // 2, w // 2] = True
    sparse = torch.where(mask, 2 + torch.rand(2, 1, h, w, generator=g, dtype=torch.float64), 0)
    out = poisson_prior(guide, sparse, tol=1e-13)
    np.testing.assert_allclose(out.numpy(), poisson_prior_scipy(guide, sparse), atol=1e-9)


# ------------------------------------------------------------------------------------------- sync-free path
FORBIDDEN = {"_local_scalar_dense", "item", "is_nonzero", "nonzero", "masked_select"}  # ops that read on the host


class _OpRecorder(TorchDispatchMode):
    """Records the ATen ops called under it; ``in_check`` tags those made inside the one pre-solve host check."""

    def __init__(self):
        super().__init__()
        self.ops = Counter()
        self.in_check = False
        self.check_ops = Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        (self.check_ops if self.in_check else self.ops)[func.overloadpacket.__name__] += 1
        return func(*args, **(kwargs or {}))


def _batch_of_patterns(h, w, dtype=torch.float32, no_anchor=True):
    """A batch with different anchor counts per sample: LiDAR rows, 500 points (or fewer), none at all."""
    cases = [_case("lidar64", h, w, seed=0, dtype=dtype), _case("uniform500", h, w, seed=1, dtype=dtype)]
    guide = torch.cat([c[0] for c in cases])
    sparse = torch.cat([c[1] for c in cases])
    if no_anchor:
        guide = torch.cat([guide, smooth_depth(h, w, seed=7, dtype=dtype)])
        sparse = torch.cat([sparse, torch.zeros(1, 1, h, w, dtype=dtype)])
    return guide, sparse


@pytest.mark.parametrize(("h", "w"), [(24, 40), (48, 80), (61, 97)])
@pytest.mark.parametrize(("dtype", "tol"), [(torch.float32, 1e-6), (torch.float64, 1e-11)])
def test_sync_free_equals_default_path(h, w, dtype, tol):
    guide, sparse = _batch_of_patterns(h, w, dtype)
    counts = (sparse > 0).flatten(1).sum(1).tolist()
    assert counts[0] != counts[1] and counts[2] == 0
    ref, ref_info = poisson_prior(guide, sparse, tol=tol, return_info=True)
    out, info = poisson_prior(guide, sparse, tol=tol, max_iter=40, sync_free=True, return_info=True)
    scale = float((ref - guide).abs().max())
    torch.testing.assert_close(out, ref, rtol=tol, atol=tol * scale)
    assert info.converged.tolist() == ref_info.converged.tolist() == [True, True, True]
    # a converged sample stops changing: the same iterations, as if the loop had stopped there
    assert info.iterations.tolist() == ref_info.iterations.tolist() and info.iterations[2] == 0
    torch.testing.assert_close(info.residual, ref_info.residual, rtol=1e-3, atol=tol * 1e-3)
    assert torch.equal(out[2], guide[2])  # no anchors: the guide itself, through the device-side where
    # a sample does not depend on what else is in the batch
    single = poisson_prior(guide[:1], sparse[:1], tol=tol, max_iter=40, sync_free=True)
    torch.testing.assert_close(out[:1], single, rtol=tol, atol=tol * scale)


def test_sync_free_default_iteration_count_and_cap():
    guide, sparse = _batch_of_patterns(48, 80, no_anchor=False)
    _, info = poisson_prior(guide, sparse, sync_free=True, return_info=True)
    assert bool(info.converged.all()) and int(info.iterations.max()) < DEFAULT_SYNC_FREE_ITER
    out, info = poisson_prior(guide, sparse, max_iter=1, sync_free=True, return_info=True)
    assert info.iterations.tolist() == [1, 1] and info.converged.tolist() == [False, False]
    ref = poisson_prior(guide, sparse, max_iter=1)
    torch.testing.assert_close(out, ref, rtol=0, atol=0)


def test_sync_free_gradients_equal_default_path():
    guide, sparse = _batch_of_patterns(24, 30, torch.float64)
    weight = torch.randn(guide.shape, generator=torch.Generator().manual_seed(0), dtype=guide.dtype)
    grads = []
    for sync_free in (False, True):
        g, s = guide.clone().requires_grad_(), sparse.clone().requires_grad_()
        (poisson_prior(g, s, tol=1e-12, max_iter=40, sync_free=sync_free) * weight).sum().backward()
        grads.append((g.grad, s.grad))
    for a, b in zip(grads[0], grads[1], strict=True):
        torch.testing.assert_close(b, a, rtol=1e-9, atol=1e-10)


def test_sync_free_gradcheck_and_double_backward():
    g = torch.Generator().manual_seed(0)
    guide = torch.rand(2, 1, 5, 6, generator=g, dtype=torch.float64, requires_grad=True)
    sparse = torch.zeros(2, 1, 5, 6, dtype=torch.float64)
    sparse[0, 0, 2, 3], sparse[0, 0, 0, 2], sparse[1, 0, 3, 1] = 1.5, 2.0, 0.7
    mask = sparse > 0
    sparse.requires_grad_()

    def fn(gd, sp):
        return poisson_prior(gd, sp, mask, tol=1e-13, max_iter=30, sync_free=True)

    assert torch.autograd.gradcheck(fn, (guide, sparse))
    assert torch.autograd.gradgradcheck(fn, (guide, sparse))


@pytest.mark.parametrize("sync_free", [False, True])
def test_huge_guides_solve_at_unit_scale(sync_free):
    # a finite guide whose norms overflow float32 (issue 13): solved at unit scale, never a NaN residual
    guide, sparse = _batch_of_patterns(24, 30, no_anchor=False)
    big_g, big_s = guide.clone(), sparse.clone()
    big_g[1], big_s[1] = guide[1] * 2.0**120, sparse[1] * 2.0**120
    out, info = poisson_prior(big_g, big_s, return_info=True, sync_free=sync_free)
    assert info.converged.tolist() == [True, True] and bool(torch.isfinite(info.residual).all())
    torch.testing.assert_close(out[1] / 2.0**120, poisson_prior(guide[1:], sparse[1:], sync_free=sync_free)[0])
    out, info = poisson_prior(torch.full_like(guide, 3e38), sparse, return_info=True, sync_free=sync_free)
    assert bool(info.converged.all()) and bool(torch.isfinite(out).all())


def test_info_never_converged_on_nan(monkeypatch):
    # where no host check may run (a compiled or captured region) a NaN guide propagates: never "converged"

    monkeypatch.setattr(_policy, "host_reads_allowed", lambda device: False)
    guide, sparse = _batch_of_patterns(24, 30, no_anchor=False)
    guide[1, 0, 5, 5] = float("nan")
    _, info = poisson_prior(guide, sparse, return_info=True, sync_free=True)
    assert info.converged.tolist() == [True, False]


def test_sync_free_keeps_the_error_contract():
    x = torch.rand(1, 1, 8, 8) + 1
    bad = x.clone()
    bad[0, 0, 3, 3] = float("nan")
    with pytest.raises(ValueError, match="guide must be finite everywhere, but it holds 1 NaN or infinite"):
        poisson_prior(bad, x, sync_free=True)
    with pytest.raises(ValueError, match="sparse must be finite where mask is True, but 1 masked value"):
        poisson_prior(x, bad, torch.ones(1, 1, 8, 8, dtype=torch.bool), sync_free=True)
    with pytest.raises(ValueError, match="max_iter must be a positive integer"):
        poisson_prior(x, x, max_iter=0, sync_free=True)
    with pytest.raises(ValueError, match=r"guide must have shape \(B, 1, H, W\)"):
        poisson_prior(x[0], x, sync_free=True)


def test_sync_free_without_host_checks_reports_bad_input(monkeypatch):
    # while torch.compile traces or a CUDA graph is captured the value checks cannot run: bad input is reported
    # through the info instead, per sample
    monkeypatch.setattr(_policy, "host_reads_allowed", lambda device: False)
    guide, sparse = _batch_of_patterns(24, 30, no_anchor=False)
    guide[1, 0, 10, 10] = float("nan")
    out, info = poisson_prior(guide, sparse, sync_free=True, return_info=True)
    assert info.converged.tolist() == [True, False]
    assert torch.isfinite(out[0]).all() and not torch.isfinite(out[1]).all()


def test_sync_free_reports_a_failed_coarse_factorisation(monkeypatch):
    real = torch.linalg.cholesky_ex

    def failing(mat, **kwargs):  # the second sample's factorisation fails
        factor, info = real(mat, **kwargs)
        factor[1] = float("nan")
        return factor, torch.tensor([0, 3], dtype=info.dtype)

    monkeypatch.setattr(torch.linalg, "cholesky_ex", failing)
    guide, sparse = _batch_of_patterns(24, 30, no_anchor=False)
    out, info = poisson_prior(guide, sparse, sync_free=True, return_info=True)
    assert info.converged.tolist() == [True, False]
    monkeypatch.undo()
    torch.testing.assert_close(out[0], poisson_prior(guide[:1], sparse[:1])[0], rtol=1e-6, atol=1e-5)


@pytest.mark.parametrize("shape", [(24, 40), (37, 53), (129, 17), (4, 300), (200, 301)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_functional_vcycle_is_bit_identical(shape, dtype):
    # the V-cycle torch.compile traces (no work vectors, no out=) computes what the eager one does, bit for bit
    h, w = shape
    unknown = torch.rand(2, h, w, generator=torch.Generator().manual_seed(h)) < 0.9
    unknown[:, [0, -1]] = False
    unknown[:, :, [0, -1]] = False
    eager = MultigridHierarchy(unknown, dtype, functional=False)
    functional = MultigridHierarchy(unknown, dtype, functional=True)
    r = eager.to_flat(torch.randn(2, h, w, dtype=dtype)) * eager.levels[0].act
    assert torch.equal(functional.vcycle(r), eager.vcycle(r))
    assert torch.equal(functional.apply(r), eager.apply(r))


@pytest.mark.parametrize(("h", "w"), [(24, 40), (52, 88)])
def test_sync_free_forward_and_backward_read_nothing_on_the_host(monkeypatch, h, w):
    guide, sparse = _batch_of_patterns(h, w, no_anchor=False)
    assert len(set((sparse > 0).flatten(1).sum(1).tolist())) == 2  # different anchor counts per sample
    guide.requires_grad_()
    sparse.requires_grad_()
    rec = _OpRecorder()
    real_checks = poisson_module.host_checks

    def tagged_checks(*args):
        rec.in_check = True
        try:
            real_checks(*args)
        finally:
            rec.in_check = False

    monkeypatch.setattr(poisson_module, "host_checks", tagged_checks)
    with rec:
        out = poisson_prior(guide, sparse, sync_free=True)
    assert not FORBIDDEN & set(rec.ops), rec.ops
    # the value checks: one host read, before the solve (the only one)
    assert sum(rec.check_ops[k] for k in FORBIDDEN) == 1, rec.check_ops
    weight = torch.randn(out.shape, generator=torch.Generator().manual_seed(0))
    with (rec := _OpRecorder()):
        (out * weight).sum().backward()
    assert not FORBIDDEN & set(rec.ops), rec.ops
    assert rec.ops["cholesky_solve"] > 0  # the adjoint solve ran under the recorder
    # as while tracing or capturing: no host read at all
    monkeypatch.setattr(_policy, "host_reads_allowed", lambda device: False)
    with (rec := _OpRecorder()):
        out = poisson_prior(guide, sparse, sync_free=True)
        (out * weight).sum().backward()
    assert not FORBIDDEN & (set(rec.ops) | set(rec.check_ops)), rec.ops
    # the default path does read on the host: the recorder sees it
    with (rec := _OpRecorder()):
        poisson_prior(guide, sparse)
    assert FORBIDDEN & set(rec.ops)


@pytest.mark.parametrize("factor", [1e-37, 1e-40, 1e38])
def test_the_prior_of_a_float32_map_at_any_finite_scale_is_that_of_the_unscaled_map(factor):
    from oasis_modules import PoissonPrior

    g = torch.Generator().manual_seed(0)
    depth = 2.0 + torch.rand(1, 1, 24, 32, generator=g)
    sparse = torch.zeros_like(depth)
    sparse[..., ::4, ::4] = depth[..., ::4, ::4]
    prior = PoissonPrior(d_max=10.0)
    ref = prior(1 / depth, sparse)
    # 1e-37 was 0.72 m off with no error: the anchors' half-range fell below float32's smallest normal
    torch.testing.assert_close(prior(factor / depth, sparse), ref, rtol=1e-5 if factor > 1e-38 else 1e-4, atol=0)


@pytest.mark.parametrize("sync_free", [False, True])
def test_a_max_iter_above_the_bound_is_refused_naming_it_the_bound_and_the_value(sync_free):
    from oasis_modules import PoissonPrior
    from oasis_modules.poisson import MAX_ITER_BOUND

    guide = torch.rand(1, 1, 8, 8) + 1
    sparse = torch.zeros_like(guide)
    sparse[..., ::3, ::3] = 2.0
    # 10**30 ran 1e30 iterations with sync_free=True: a hang
    for value in (10**30, MAX_ITER_BOUND + 1):
        match = rf"max_iter must be at most MAX_ITER_BOUND=100000 .*got {value}\."
        with pytest.raises(ValueError, match=match):
            poisson_prior(guide, sparse, max_iter=value, sync_free=sync_free)
        with pytest.raises(ValueError, match=match):
            PoissonPrior(max_iter=value, sync_free=sync_free)
    assert poisson_prior(guide, sparse, max_iter=MAX_ITER_BOUND).isfinite().all()
