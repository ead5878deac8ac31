"""The metric classes against a numpy reference of the KITTI devkit formulas, masks, units, and DDP."""

from __future__ import annotations

import json
import socket

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp

from oasis_modules.metrics import KITTIMetrics, PooledMAE, PooledRMSE, valid_depth_mask


def devkit_reference(preds, gts) -> dict[str, float]:
    """The devkit's per-image errors (metres, 1/m) averaged over images, in mm and 1/km; images without GT skipped."""
    per = []
    for p, g in zip(preds, gts, strict=True):
        p, g = np.asarray(p, np.float64).ravel(), np.asarray(g, np.float64).ravel()
        m = np.isfinite(g) & (g > 0)
        if not m.any():
            continue
        e, ie = p[m] - g[m], 1.0 / p[m] - 1.0 / g[m]
        per.append([np.sqrt(np.mean(e**2)), np.mean(np.abs(e)), np.sqrt(np.mean(ie**2)), np.mean(np.abs(ie))])
    rmse, mae, irmse, imae = 1000.0 * np.mean(per, axis=0)
    return {"rmse_mm": rmse, "mae_mm": mae, "irmse_1km": irmse, "imae_1km": imae}


def pooled_reference(preds, gts) -> tuple[float, float]:
    """RMSE and MAE (metres) over all valid pixels of all images."""
    errors = []
    for p, g in zip(preds, gts, strict=True):
        p, g = np.asarray(p, np.float64).ravel(), np.asarray(g, np.float64).ravel()
        m = np.isfinite(g) & (g > 0)
        errors.append(p[m] - g[m])
    e = np.concatenate(errors)
    return float(np.sqrt(np.mean(e**2))), float(np.mean(np.abs(e)))


def random_batches(seed: int, batches: int = 3):
    """Batches of KITTI-like maps whose images have very different valid fractions (one has none)."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for b in range(batches):
        gt = 5 + 75 * torch.rand(2 + b, 1, 12, 20, generator=g, dtype=torch.float64)
        density = torch.tensor([0.05, 0.9, 0.3, 0.0, 0.6][: 2 + b]).view(-1, 1, 1, 1)
        gt = torch.where(torch.rand(gt.shape, generator=g, dtype=torch.float64) < density, gt, torch.zeros_like(gt))
        pred = (gt + torch.randn(gt.shape, generator=g, dtype=torch.float64)).clamp_min(0.5)
        out.append((pred.float(), gt.float()))
    return out


def test_against_numpy_reference_over_several_batches():
    batches = random_batches(0)
    kitti, rmse, mae = KITTIMetrics(), PooledRMSE(), PooledMAE()
    for pred, gt in batches:
        for m in (kitti, rmse, mae):
            m.update(pred, gt)
    preds = [p.numpy() for pb, _ in batches for p in pb]
    gts = [g.numpy() for _, gb in batches for g in gb]
    ref = devkit_reference(preds, gts)
    got = {k: v.item() for k, v in kitti.compute().items()}
    assert got == pytest.approx(ref, rel=1e-12)
    assert int(kitti.num_images) == 8 and int(kitti.num_skipped) == 1  # the 4th image of the last batch has no GT
    ref_rmse, ref_mae = pooled_reference(preds, gts)
    assert rmse.compute().item() == pytest.approx(ref_rmse, rel=1e-12)
    assert mae.compute().item() == pytest.approx(ref_mae, rel=1e-12)


def test_per_image_and_pooled_differ_on_a_crafted_case():
    # image A: 1 valid pixel, 10 m off; image B: 99 valid pixels, exact
    gt = torch.zeros(2, 1, 10, 10)
    gt[0, 0, 0, 0] = 20.0
    gt[1, 0].view(-1)[:99] = 20.0
    pred = torch.full_like(gt, 20.0)
    pred[0, 0, 0, 0] = 10.0
    kitti, rmse, mae = KITTIMetrics(), PooledRMSE(unit="mm"), PooledMAE(unit="mm")
    for m in (kitti, rmse, mae):
        m.update(pred, gt)
    out = kitti.compute()
    assert out["rmse_mm"].item() == pytest.approx(5000.0)  # (10 m + 0) / 2 images
    assert out["mae_mm"].item() == pytest.approx(5000.0)
    assert out["imae_1km"].item() == pytest.approx(1000 * (1 / 10 - 1 / 20) / 2)
    assert rmse.compute().item() == pytest.approx(1000.0)  # sqrt(100 m^2 / 100 pixels)
    assert mae.compute().item() == pytest.approx(100.0)  # 10 m / 100 pixels
    assert devkit_reference(pred.numpy(), gt.numpy())["rmse_mm"] == pytest.approx(5000.0)


def test_mask_ignores_missing_and_invalid_ground_truth():
    gt = torch.tensor([[[2.0, 0.0, float("nan"), -3.0, float("inf"), 4.0]]])
    pred = torch.tensor([[[3.0, float("nan"), float("inf"), -1.0, 0.0, 4.0]]])  # junk only where gt is invalid
    assert valid_depth_mask(gt).sum() == 2
    rmse = PooledRMSE()
    rmse.update(pred, gt)
    assert rmse.compute().item() == pytest.approx(np.sqrt(0.5))
    kitti = KITTIMetrics()
    kitti.update(pred, gt)
    assert kitti.compute()["mae_mm"].item() == pytest.approx(500.0)


def test_shapes_accepted_and_rejected():
    pred, gt = torch.rand(3, 1, 4, 5) + 1, torch.rand(3, 1, 4, 5) + 1
    a, b = KITTIMetrics(), KITTIMetrics()
    a.update(pred, gt)
    b.update(pred[:, 0], gt[:, 0])
    assert {k: v.item() for k, v in a.compute().items()} == {k: v.item() for k, v in b.compute().items()}
    with pytest.raises(ValueError, match=r"preds must have the same shape as target"):
        PooledRMSE().update(pred[:, :, :3], gt)
    with pytest.raises(ValueError, match=r"target must have shape \(B, 1, H, W\) or \(B, H, W\), got \(3, 2, 4, 5\)"):
        PooledMAE().update(pred.expand(3, 2, 4, 5), gt.expand(3, 2, 4, 5))
    with pytest.raises(TypeError, match="preds must be a floating tensor"):
        KITTIMetrics().update(pred.long(), gt)


def test_bad_predictions_are_errors():
    gt = torch.full((1, 1, 2, 2), 5.0)
    with pytest.raises(ValueError, match=r"preds must be finite where target is valid, but 1 such value"):
        PooledRMSE().update(torch.tensor([[[[1.0, float("nan")], [1.0, 1.0]]]]), gt)
    with pytest.raises(ValueError, match=r"preds must be positive where target is valid .* clamp_pred"):
        KITTIMetrics().update(torch.zeros_like(gt), gt)
    clamped = KITTIMetrics(clamp_pred=1e-3)
    clamped.update(torch.zeros_like(gt), gt)
    assert clamped.compute()["imae_1km"].item() == pytest.approx(1000 * (1 / 1e-3 - 1 / 5))
    with pytest.raises(ValueError, match="clamp_pred must be a positive number"):
        KITTIMetrics(clamp_pred=0.0)
    with pytest.raises(ValueError, match="unit must be one of"):
        PooledRMSE(unit="cm")


def test_compute_without_valid_pixels_and_reset():
    m = KITTIMetrics()
    m.update(torch.ones(2, 1, 3, 3), torch.zeros(2, 1, 3, 3))
    assert int(m.num_skipped) == 2
    with pytest.raises(RuntimeError, match="no image with a valid ground-truth pixel"):
        m.compute()
    p = PooledRMSE()
    with pytest.warns(UserWarning, match="before the ``update``"), pytest.raises(RuntimeError, match="no valid ground"):
        p.compute()
    p.update(torch.full((1, 2, 2), 3.0), torch.full((1, 2, 2), 1.0))
    assert p.compute().item() == pytest.approx(2.0)
    p.reset()
    p.update(torch.full((1, 2, 2), 1.5), torch.full((1, 2, 2), 1.0))
    assert p.compute().item() == pytest.approx(0.5)


def _ddp_worker(rank: int, world: int, port: int, out: str) -> None:
    torch.distributed.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world)
    try:
        metrics = {"kitti": KITTIMetrics(), "rmse": PooledRMSE(), "mae": PooledMAE()}
        for i, (pred, gt) in enumerate(random_batches(1, batches=4)):
            if i % world == rank:  # rank 0 gets batches 0 and 2, rank 1 batches 1 and 3: different sizes and counts
                for m in metrics.values():
                    m.update(pred, gt)
        result = {k: v.item() for k, v in metrics["kitti"].compute().items()}
        result.update(rmse=metrics["rmse"].compute().item(), mae=metrics["mae"].compute().item())
        with open(f"{out}.{rank}", "w") as f:
            json.dump(result, f)
    finally:
        torch.distributed.destroy_process_group()


def test_ddp_two_processes_match_one(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    # fork (CPU only here) skips re-importing torch in the children; spawn where fork does not exist
    method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
    mp.start_processes(_ddp_worker, args=(2, port, str(tmp_path / "out")), nprocs=2, join=True, start_method=method)
    batches = random_batches(1, batches=4)
    preds = [p.numpy() for pb, _ in batches for p in pb]
    gts = [g.numpy() for _, gb in batches for g in gb]
    ref = devkit_reference(preds, gts)
    ref["rmse"], ref["mae"] = pooled_reference(preds, gts)
    for rank in (0, 1):
        got = json.loads((tmp_path / f"out.{rank}").read_text())
        assert got == pytest.approx(ref, rel=1e-9)
