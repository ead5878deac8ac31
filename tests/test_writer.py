"""The previews of ``lightning_app.writer``: a prediction beside its ground truth, with the RMSE."""

import cv2
import numpy as np
import torch

from lightning_app.figures import colorize_depth, preview_with_ground_truth
from lightning_app.writer import DepthPredictionWriter

H, W = 40, 96


def _maps(width=W):
    gt = np.tile(np.linspace(4.0, 40.0, width, dtype=np.float32), (H, 1))
    gt[:12] = 0.0  # no ground truth above the top beam
    depth = np.where(gt > 0, gt + 0.5, 20.0).astype(np.float32)
    return depth, gt


def test_without_a_ground_truth_the_preview_is_the_coloured_map():
    depth, gt = _maps()
    np.testing.assert_array_equal(preview_with_ground_truth(depth, None, 50.0), colorize_depth(depth, 50.0))
    empty = np.zeros_like(gt)  # a ground truth without a valid pixel: nothing to show
    np.testing.assert_array_equal(preview_with_ground_truth(depth, empty, 50.0), colorize_depth(depth, 50.0))


def test_with_a_ground_truth_both_panels_are_coloured_alike_and_missing_is_grey():
    depth, gt = _maps()
    image = preview_with_ground_truth(torch.from_numpy(depth)[None], torch.from_numpy(gt)[None], 50.0)
    assert image.dtype == np.uint8 and image.shape[1] == 2 * W + 2
    alone = colorize_depth(depth, 50.0, d_min=float(min(depth.min(), gt[gt > 0].min())), colorbar=False)
    rows = [r for r in range(image.shape[0] - H + 1) if np.array_equal(image[r : r + H, :W], alone)]
    assert len(rows) == 1, "the prediction panel is the map coloured over the common range"
    top = rows[0]
    truth = image[top : top + H, W + 2 :]
    assert (truth[:12] == 128).all(), "no ground truth: neutral grey"
    gt_alone = colorize_depth(gt, 50.0, d_min=float(min(depth.min(), gt[gt > 0].min())), colorbar=False)
    np.testing.assert_array_equal(truth[12:], gt_alone[12:])  # the same colour range as the prediction's


def test_the_rmse_in_the_title_is_the_rmse_over_the_ground_truth_pixels(monkeypatch):
    depth, gt = _maps(width=480)  # wide enough for the whole title
    texts = []
    real = cv2.putText

    def spy(img, text, *args, **kwargs):
        texts.append(text)
        return real(img, text, *args, **kwargs)

    monkeypatch.setattr(cv2, "putText", spy)
    preview_with_ground_truth(depth, gt, 50.0)
    valid = gt > 0
    rmse = float(np.sqrt(np.mean((depth[valid] - gt[valid]) ** 2)))  # 0.5 m everywhere
    assert f"prediction: RMSE {rmse:.3f} m ({int(valid.sum())} px)" in texts
    assert "ground truth (grey: none)" in texts


def test_the_prediction_writer_puts_the_ground_truth_beside_the_prediction(tmp_path):
    depth, gt = _maps()
    writer = DepthPredictionWriter(output_dir=str(tmp_path), d_max=50.0)
    batch = {"gt": torch.from_numpy(gt)[None, None]}
    prediction = {"depth": torch.from_numpy(depth)[None, None], "key": ["frame"]}
    writer.write_on_batch_end(None, None, prediction, None, batch, 0, 0)
    preview = cv2.imread(str(tmp_path / "frame_preview.png"))
    assert preview.shape[1] == 2 * W + 2
    writer = DepthPredictionWriter(output_dir=str(tmp_path / "no_gt"), d_max=50.0)
    writer.write_on_batch_end(None, None, prediction, None, {}, 0, 0)
    assert cv2.imread(str(tmp_path / "no_gt" / "frame_preview.png")).shape[1] == W
