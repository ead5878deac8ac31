import sys

import pytest
import torch
from _scenes import lidar_rows, smooth_depth

from oasis_modules import PoissonPrior, align_scale_shift, poisson_prior


def _inputs(h=48, w=64):
    depth = smooth_depth(h, w, dtype=torch.float32)
    mask = lidar_rows(h, w, lines=16)
    sparse = torch.where(mask, depth, torch.zeros_like(depth))
    relative = 2.5 / depth + 0.1
    return depth, sparse, relative


def test_forward_is_alignment_then_solve():
    depth, sparse, relative = _inputs()
    module = PoissonPrior(space="disparity", d_max=80.0)
    prior, aligned = module(relative, sparse, return_aligned=True)
    ref_aligned, _, _ = align_scale_shift(relative, sparse, d_max=80.0)
    torch.testing.assert_close(aligned, ref_aligned, atol=0, rtol=0)
    torch.testing.assert_close(prior, poisson_prior(ref_aligned, sparse), atol=0, rtol=0)
    torch.testing.assert_close(module(relative, sparse), prior, atol=0, rtol=0)
    # an exact affine disparity is completed exactly
    torch.testing.assert_close(prior, depth, atol=1e-3, rtol=1e-4)


def test_no_parameters_and_repr():
    module = PoissonPrior(space="depth", robust=False, d_max=10.0, tol=1e-5, max_iter=50)
    assert list(module.parameters()) == [] and list(module.buffers()) == []
    assert repr(module) == (
        "PoissonPrior(space='depth', robust=False, d_max=10.0, tol=1e-05, max_iter=50, sync_free=False)"
    )
    assert "max_iter=None (500)" in repr(PoissonPrior())
    assert "max_iter=None (20), sync_free=True" in repr(PoissonPrior(sync_free=True))


@pytest.mark.parametrize("space", ["disparity", "depth"])
def test_sync_free_equals_default_path(space):
    _, sparse, relative = _inputs(40, 64)
    sparse, relative = torch.cat([sparse, sparse]), torch.cat([relative, relative.flip(-1)])
    sparse[1, :, :20] = 0  # different anchor counts per sample
    if space == "depth":
        relative = 1.0 / relative
    want = PoissonPrior(space=space, d_max=80.0)(relative, sparse, return_aligned=True)
    got = PoissonPrior(space=space, d_max=80.0, sync_free=True)(relative, sparse, return_aligned=True)
    for a, b in zip(got, want, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)


def test_differentiable_with_respect_to_both_inputs():
    _, sparse, relative = _inputs(16, 20)
    relative = relative.double().requires_grad_()
    sparse = sparse.double().requires_grad_()
    PoissonPrior(d_max=80.0)(relative, sparse).sum().backward()
    assert torch.isfinite(relative.grad).all() and relative.grad.abs().sum() > 0
    assert torch.isfinite(sparse.grad).all() and sparse.grad.abs().sum() > 0


def test_scripted_use_inside_a_model():
    class Net(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.prior = PoissonPrior(d_max=80.0)
            self.scale = torch.nn.Parameter(torch.ones(()))

        def forward(self, relative, sparse):
            return self.prior(relative * self.scale, sparse)

    _, sparse, relative = _inputs(16, 20)
    net = Net()
    net(relative, sparse).mean().backward()
    assert net.scale.grad is not None and torch.isfinite(net.scale.grad)


def test_bad_configuration():
    with pytest.raises(ValueError, match="space must be one of"):
        PoissonPrior(space="inverse")
    with pytest.raises(ValueError, match="d_max must be None or a finite number above 0.001, got 0"):
        PoissonPrior(d_max=0)
    with pytest.raises(ValueError, match="tol must be a number in"):
        PoissonPrior(tol=2.0)
    with pytest.raises(ValueError, match="max_iter must be a positive integer"):
        PoissonPrior(max_iter=-3)


def test_few_anchors_batch_fallback():
    g = torch.Generator().manual_seed(0)
    depth = 2.0 + 8.0 * torch.rand(3, 1, 20, 24, generator=g)
    sparse = torch.zeros_like(depth)
    sparse[..., ::3, ::3] = depth[..., ::3, ::3]
    sparse[1] = 0.0
    sparse[1, 0, 5, 5] = depth[1, 0, 5, 5]  # one point: a crop above the top beam
    relative = 0.5 / depth + 0.1  # one affine map for the whole batch: the borrowed fit is the right one
    with pytest.raises(ValueError, match=r"sample\(s\) \[1\] have \[1\]"):
        PoissonPrior(d_max=20.0)(relative, sparse)
    with pytest.warns(RuntimeWarning, match=r"sample\(s\) \[1\] have fewer than 2 anchors"):
        prior, aligned = PoissonPrior(d_max=20.0, few_anchors="batch")(relative, sparse, return_aligned=True)
    torch.testing.assert_close(aligned[1], depth[1], rtol=1e-3, atol=1e-3)
    assert prior[1, 0, 5, 5] == sparse[1, 0, 5, 5]  # its one anchor still holds
    ref = PoissonPrior(d_max=20.0)(relative[[0, 2]], sparse[[0, 2]])
    torch.testing.assert_close(prior[[0, 2]], ref)
    with pytest.raises(ValueError, match="few_anchors must be 'error' or 'batch'"):
        PoissonPrior(few_anchors="skip")


def _one_point_batch():
    g = torch.Generator().manual_seed(0)
    depth = 2.0 + 8.0 * torch.rand(3, 1, 20, 24, generator=g)
    sparse = torch.zeros_like(depth)
    sparse[..., ::3, ::3] = depth[..., ::3, ::3]
    sparse[1] = 0.0
    sparse[1, 0, 5, 5] = depth[1, 0, 5, 5]
    return 0.5 / depth + 0.1, sparse


def test_few_anchors_error_names_the_batch_option():
    relative, sparse = _one_point_batch()
    advice = r"sample\(s\) \[1\] have \[1\] .*\. PoissonPrior\(few_anchors='batch'\) aligns"
    with pytest.raises(ValueError, match=advice):
        PoissonPrior(d_max=20.0)(relative, sparse)
    with pytest.raises(ValueError, match=r"too few\.$"):  # one sample: nothing to borrow, no advice to borrow
        PoissonPrior(d_max=20.0)(relative[1:2], sparse[1:2])
    with pytest.raises(ValueError, match="few_anchors='batch' borrows .* but no sample has 2 anchors"):
        PoissonPrior(d_max=20.0, few_anchors="batch")(relative, torch.zeros_like(sparse))


def test_few_anchors_batch_warning_points_at_the_callers_line():
    relative, sparse = _one_point_batch()
    prior = PoissonPrior(d_max=20.0, few_anchors="batch")
    with pytest.warns(RuntimeWarning, match="few_anchors='batch'") as caught:
        line = sys._getframe().f_lineno + 1
        prior(relative, sparse)  # through nn.Module.__call__: the warning names this line, not torch's module.py
        prior.forward(relative, sparse)
    records = [(r.filename, r.lineno) for r in caught]
    assert records == [(__file__, line), (__file__, line + 1)], records
