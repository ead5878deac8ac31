import math

import numpy as np
import pytest
import torch

from oasis_modules.losses import DepthCompletionLoss, l1_l2_loss, silog_loss


def _pair(b=3, h=6, w=7, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    gt = 1.0 + 9.0 * torch.rand(b, 1, h, w, generator=g, dtype=dtype)
    gt = torch.where(torch.rand(b, 1, h, w, generator=g) < 0.4, torch.zeros_like(gt), gt)  # 0 = missing
    pred = 1.0 + 9.0 * torch.rand(b, 1, h, w, generator=g, dtype=dtype)
    return pred, gt


# ----------------------------------------------------------------------------- independent numpy references
def _np_l1l2(pred, gt):
    out = []
    for p, g in zip(pred, gt, strict=True):
        v = np.isfinite(g) & (g > 0)
        e = p[v] - g[v]
        out.append(np.mean(np.abs(e) + e**2) if v.any() else 0.0)
    return np.array(out)


def _np_silog(pred, gt, lam, eps, d_max=None, root=False):
    """The paper's eq. (silog) per sample, with lambda and the square root as the deviation's knobs."""
    out = []
    for p, g in zip(pred, gt, strict=True):
        v = np.isfinite(g) & (g > 0)
        if not v.any():
            out.append(0.0)
            continue
        pn, gn = (p[v], g[v]) if d_max is None else (p[v] / d_max, g[v] / d_max)
        d = np.log(np.maximum(pn, 0.0) + eps) - np.log(gn + eps)
        var = max(np.mean(d**2) - lam * np.mean(d) ** 2, 0.0)
        out.append(math.sqrt(var) if root else var)
    return np.array(out)


def _np_paper_objective(pred, gt, d_max, eps):
    """L = L_l1l2 + L_silog on depths / d_max, transcribed from the paper's equations (mask, l1l2, silog)."""
    out = []
    for p, g in zip(pred, gt, strict=True):
        m = (g > 0).astype(np.float64)
        n = max(1.0, m.sum())
        if m.sum() == 0:
            out.append(0.0)
            continue
        pn, gn = p / d_max, np.where(m > 0, g, 0.0) / d_max
        e = (pn - gn) * m
        l1l2 = np.sum(np.abs(e) + e**2) / n
        d = (np.log(np.maximum(pn, 0.0) + eps) - np.log(gn + eps)) * m
        silog = np.sum(d**2) / n - (np.sum(d) / n) ** 2
        out.append(l1l2 + silog)
    return np.array(out)


def test_l1_l2_matches_numpy_for_every_reduction():
    pred, gt = _pair()
    per = _np_l1l2(pred.numpy(), gt.numpy())
    np.testing.assert_allclose(l1_l2_loss(pred, gt, reduction="none").numpy(), per, rtol=1e-12)
    np.testing.assert_allclose(l1_l2_loss(pred, gt).item(), per.mean(), rtol=1e-12)
    v = gt.numpy() > 0
    e = (pred.numpy() - gt.numpy())[v]
    np.testing.assert_allclose(l1_l2_loss(pred, gt, reduction="pixel").item(), np.mean(np.abs(e) + e**2), rtol=1e-12)


@pytest.mark.parametrize("root", [False, True])
@pytest.mark.parametrize("lam", [0.0, 0.5, 0.85, 1.0])
def test_silog_matches_numpy(lam, root):
    pred, gt = _pair(seed=1)
    pred[0, 0, 0, :3] = 0.0  # a refiner output may be 0: finite through eps
    per = _np_silog(pred.numpy(), gt.numpy(), lam, 1e-3, root=root)
    kw = dict(variance_focus=lam, eps=1e-3, sqrt=root)
    np.testing.assert_allclose(silog_loss(pred, gt, reduction="none", **kw).numpy(), per, rtol=1e-10)
    np.testing.assert_allclose(silog_loss(pred, gt, **kw).item(), per.mean(), rtol=1e-10)
    v = gt.numpy() > 0
    d = np.log(pred.numpy()[v] + 1e-3) - np.log(gt.numpy()[v] + 1e-3)
    var = np.mean(d**2) - lam * np.mean(d) ** 2
    pooled = math.sqrt(var) if root else var
    np.testing.assert_allclose(silog_loss(pred, gt, reduction="pixel", **kw).item(), pooled, rtol=1e-10)


def test_the_default_objective_is_the_papers():
    pred, gt = _pair(b=4, seed=11)
    pred[1, 0, 2, :4] = 0.0  # a prediction of 0: finite
    gt[3] = 0.0  # a frame without valid ground truth: its term is 0
    ref = _np_paper_objective(pred.numpy(), gt.numpy(), d_max=12.0, eps=1e-4)
    loss = DepthCompletionLoss(d_max=12.0)
    per = DepthCompletionLoss(d_max=12.0, reduction="none")(pred, gt)
    np.testing.assert_allclose(per.numpy(), ref, rtol=1e-10)
    assert per[3] == 0
    # "mean": over the frames that have ground truth (our choice; the paper does not say how a batch is reduced)
    np.testing.assert_allclose(loss(pred, gt).item(), ref[:3].mean(), rtol=1e-10)
    # the functions' own defaults are the paper's forms (variance SI-log, lambda = 1, no square root)
    np.testing.assert_allclose(
        silog_loss(pred, gt, d_max=12.0, reduction="none").numpy(),
        _np_silog(pred.numpy(), gt.numpy(), 1.0, 1e-4, d_max=12.0),
        rtol=1e-10,
    )
    np.testing.assert_allclose(
        l1_l2_loss(pred, gt, d_max=12.0, reduction="none").numpy(),
        _np_l1l2(pred.numpy() / 12.0, gt.numpy() / 12.0),
        rtol=1e-12,
    )
    p = pred.clone().requires_grad_()
    loss(p, gt).backward()
    assert torch.isfinite(p.grad).all() and p.grad[3].abs().max() == 0


def test_the_metre_square_root_form_stays_reachable():
    pred, gt = _pair(seed=12)
    old = DepthCompletionLoss(d_max=None, w_silog=0.1, variance_focus=0.85, sqrt=True, eps=1e-3)
    ref = _np_l1l2(pred.numpy(), gt.numpy()) + 0.1 * _np_silog(pred.numpy(), gt.numpy(), 0.85, 1e-3, root=True)
    np.testing.assert_allclose(old(pred, gt).item(), ref.mean(), rtol=1e-10)
    assert "d_max=None" in repr(old) and "sqrt=True" in repr(old)


def test_term_shares_of_the_papers_form_and_of_the_metre_form():
    # a KITTI-like prediction error (a few decimetres typical, metres at edges): in metres L2 dominates, in the
    # paper's normalised form the L1 term does and SI-log carries a real share
    g = torch.Generator().manual_seed(0)
    gt = 5.0 + 60.0 * torch.rand(1, 1, 64, 64, generator=g, dtype=torch.float64)
    pred = gt * (1 + 0.05 * torch.randn(1, 1, 64, 64, generator=g, dtype=torch.float64))
    _, paper = DepthCompletionLoss(d_max=80.0)(pred, gt, return_terms=True)
    _, metre = DepthCompletionLoss(d_max=None, w_silog=0.1, variance_focus=0.85, sqrt=True, eps=1e-3)(
        pred, gt, return_terms=True
    )
    assert paper["silog"] / (paper["l1_l2"] + paper["silog"]) > 0.05
    assert 0.1 * metre["silog"] / (metre["l1_l2"] + 0.1 * metre["silog"]) < 0.01


def test_silog_is_scale_invariant_with_lambda_one_and_zero_at_the_truth():
    _, gt = _pair(seed=2)
    pred = torch.where(gt > 0, gt, torch.rand_like(gt))
    assert silog_loss(pred, gt).item() == 0.0
    assert silog_loss(pred, gt, sqrt=True).item() == 0.0
    assert silog_loss(3.0 * pred, gt, variance_focus=1.0, eps=1e-12).item() < 1e-12
    assert l1_l2_loss(pred, gt).item() == 0.0
    # the gradient at a perfect prediction is zero, not NaN
    for root in (False, True):
        p = pred.clone().requires_grad_()
        silog_loss(p, gt, sqrt=root).backward()
        assert torch.isfinite(p.grad).all() and p.grad.abs().max() == 0


@pytest.mark.parametrize("loss", [l1_l2_loss, silog_loss, DepthCompletionLoss(w_l1l2=1.0, w_silog=2.0)])
@pytest.mark.parametrize("reduction", ["mean", "pixel", "none"])
def test_no_valid_ground_truth_gives_zero_and_zero_gradient(loss, reduction):
    pred = torch.rand(2, 1, 5, 5, dtype=torch.float64, requires_grad=True)
    gt = torch.zeros(2, 1, 5, 5, dtype=torch.float64)
    gt[0, 0, 0, 0], gt[0, 0, 1, 1], gt[0, 0, 2, 2] = float("nan"), float("inf"), -3.0  # all invalid
    if isinstance(loss, DepthCompletionLoss):
        loss = DepthCompletionLoss(w_l1l2=1.0, w_silog=2.0, reduction=reduction)
        value = loss(pred, gt)
    else:
        value = loss(pred, gt, reduction=reduction)
    assert torch.equal(value, torch.zeros_like(value))
    value.sum().backward()
    assert torch.equal(pred.grad, torch.zeros_like(pred))


@pytest.mark.parametrize("loss", [l1_l2_loss, silog_loss])
def test_a_sample_without_ground_truth_neither_counts_nor_dilutes(loss):
    pred, gt = _pair(b=2, seed=3)
    empty = torch.cat([gt[:1], torch.zeros_like(gt[1:])])
    per = loss(pred, empty, reduction="none")
    assert per[1] == 0
    torch.testing.assert_close(loss(pred, empty), per[0])  # the mean over the samples with ground truth
    torch.testing.assert_close(loss(pred[:1], gt[:1]), per[0])


@pytest.mark.parametrize("loss", [l1_l2_loss, silog_loss])
def test_invalid_pixels_never_reach_values_or_gradients(loss):
    pred, gt = _pair(seed=4)
    clean = loss(pred, gt)
    bad_gt = torch.where(gt > 0, gt, torch.full_like(gt, float("nan")))
    bad_gt[0, 0, 0, 0] = float("inf") if gt[0, 0, 0, 0] == 0 else gt[0, 0, 0, 0]
    bad_pred = torch.where(gt > 0, pred, torch.full_like(pred, float("nan"))).requires_grad_()
    value = loss(bad_pred, bad_gt)
    torch.testing.assert_close(value, clean)
    value.backward()
    assert torch.isfinite(bad_pred.grad).all()
    assert bool((bad_pred.grad[gt == 0] == 0).all()) and bad_pred.grad.abs().sum() > 0


def test_mask_restricts_the_valid_pixels():
    pred, gt = _pair(seed=5)
    mask = torch.zeros_like(gt, dtype=torch.bool)
    mask[..., :3, :] = True
    gt_masked = torch.where(mask, gt, torch.zeros_like(gt))
    for loss in (l1_l2_loss, silog_loss):
        torch.testing.assert_close(loss(pred, gt, mask), loss(pred, gt_masked))
        torch.testing.assert_close(loss(pred, gt, mask.double()), loss(pred, gt_masked))


def test_gradcheck_float64():
    pred, gt = _pair(b=2, h=3, w=4, seed=6)
    pred.requires_grad_()
    for reduction in ("mean", "pixel", "none"):
        assert torch.autograd.gradcheck(lambda p, r=reduction: l1_l2_loss(p, gt, reduction=r), (pred,))
        assert torch.autograd.gradcheck(lambda p, r=reduction: silog_loss(p, gt, reduction=r), (pred,))
        assert torch.autograd.gradcheck(lambda p, r=reduction: silog_loss(p, gt, reduction=r, sqrt=True), (pred,))
        assert torch.autograd.gradcheck(
            lambda p, r=reduction: DepthCompletionLoss(d_max=10.0, reduction=r)(p, gt), (pred,)
        )


def test_combined_loss():
    pred, gt = _pair(seed=7)
    loss = DepthCompletionLoss(w_l1l2=0.5, w_silog=2.0, d_max=None, variance_focus=0.5, eps=0.01)
    total, terms = loss(pred, gt, return_terms=True)
    torch.testing.assert_close(terms["l1_l2"], l1_l2_loss(pred, gt))
    torch.testing.assert_close(terms["silog"], silog_loss(pred, gt, variance_focus=0.5, eps=0.01))
    torch.testing.assert_close(total, 0.5 * terms["l1_l2"] + 2.0 * terms["silog"])
    only = DepthCompletionLoss(w_l1l2=1.0, w_silog=0.0)
    assert list(only(pred, gt, return_terms=True)[1]) == ["l1_l2"]
    assert "w_silog=0.0" in repr(only)
    float_pred = pred.float()
    assert DepthCompletionLoss()(float_pred, gt.float()).dtype == torch.float32


def test_bad_arguments():
    pred, gt = _pair()
    with pytest.raises(ValueError, match="reduction must be one of"):
        l1_l2_loss(pred, gt, reduction="sum")
    with pytest.raises(ValueError, match="variance_focus must be a number in"):
        silog_loss(pred, gt, variance_focus=1.5)
    with pytest.raises(ValueError, match="eps must be a positive finite number"):
        silog_loss(pred, gt, eps=0.0)
    with pytest.raises(ValueError, match="gt must have the batch size and spatial size of pred"):
        l1_l2_loss(pred, gt[..., :-1])
    with pytest.raises(ValueError, match=r"pred must have shape \(B, 1, H, W\)"):
        l1_l2_loss(pred[:, 0], gt)
    with pytest.raises(TypeError, match="gt must be a floating point tensor"):
        l1_l2_loss(pred, gt.long())
    with pytest.raises(ValueError, match="d_max must be a positive finite number"):
        l1_l2_loss(pred, gt, d_max=0.0)
    with pytest.raises(ValueError, match="d_max must be a positive finite number"):
        DepthCompletionLoss(d_max=-1.0)
    with pytest.raises(ValueError, match="w_silog must be a non-negative finite number"):
        DepthCompletionLoss(w_silog=-1.0)
    with pytest.raises(ValueError, match="at least one of w_l1l2 and w_silog must be positive"):
        DepthCompletionLoss(w_l1l2=0.0, w_silog=0.0)
