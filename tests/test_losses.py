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


def _np_silog(pred, gt, lam, eps):
    out = []
    for p, g in zip(pred, gt, strict=True):
        v = np.isfinite(g) & (g > 0)
        if not v.any():
            out.append(0.0)
            continue
        d = np.log(np.maximum(p[v], eps)) - np.log(np.maximum(g[v], eps))
        out.append(math.sqrt(max(np.mean(d**2) - lam * np.mean(d) ** 2, 0.0)))
    return np.array(out)


def test_l1_l2_matches_numpy_for_every_reduction():
    pred, gt = _pair()
    per = _np_l1l2(pred.numpy(), gt.numpy())
    np.testing.assert_allclose(l1_l2_loss(pred, gt, reduction="none").numpy(), per, rtol=1e-12)
    np.testing.assert_allclose(l1_l2_loss(pred, gt).item(), per.mean(), rtol=1e-12)
    v = gt.numpy() > 0
    e = (pred.numpy() - gt.numpy())[v]
    np.testing.assert_allclose(l1_l2_loss(pred, gt, reduction="pixel").item(), np.mean(np.abs(e) + e**2), rtol=1e-12)


@pytest.mark.parametrize("lam", [0.0, 0.5, 0.85, 1.0])
def test_silog_matches_numpy(lam):
    pred, gt = _pair(seed=1)
    pred[0, 0, 0, :3] = 0.0  # a refiner output may be 0: clamped at eps
    per = _np_silog(pred.numpy(), gt.numpy(), lam, 1e-3)
    np.testing.assert_allclose(silog_loss(pred, gt, variance_focus=lam, reduction="none").numpy(), per, rtol=1e-10)
    np.testing.assert_allclose(silog_loss(pred, gt, variance_focus=lam).item(), per.mean(), rtol=1e-10)
    v = gt.numpy() > 0
    d = np.log(np.maximum(pred.numpy()[v], 1e-3)) - np.log(gt.numpy()[v])
    pooled = math.sqrt(np.mean(d**2) - lam * np.mean(d) ** 2)
    np.testing.assert_allclose(silog_loss(pred, gt, variance_focus=lam, reduction="pixel").item(), pooled, rtol=1e-10)


def test_silog_is_scale_invariant_with_lambda_one_and_zero_at_the_truth():
    _, gt = _pair(seed=2)
    pred = torch.where(gt > 0, gt, torch.rand_like(gt))
    assert silog_loss(pred, gt).item() == 0.0
    assert silog_loss(3.0 * pred, gt, variance_focus=1.0).item() < 1e-6
    assert l1_l2_loss(pred, gt).item() == 0.0
    # the gradient at a perfect prediction is zero, not NaN
    p = pred.clone().requires_grad_()
    silog_loss(p, gt).backward()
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


def test_combined_loss():
    pred, gt = _pair(seed=7)
    loss = DepthCompletionLoss(w_l1l2=0.5, w_silog=2.0, variance_focus=0.5, eps=0.01)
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
    with pytest.raises(ValueError, match="w_silog must be a non-negative finite number"):
        DepthCompletionLoss(w_silog=-1.0)
    with pytest.raises(ValueError, match="at least one of w_l1l2 and w_silog must be positive"):
        DepthCompletionLoss(w_l1l2=0.0, w_silog=0.0)
