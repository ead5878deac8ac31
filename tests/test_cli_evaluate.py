"""``oasis-dc complete`` and ``evaluate`` without monocular weights, and ``evaluate`` on any folder layout.

Issue 14, items 5 and 6: ``complete --method laplace|nearest|morphological``, ``evaluate`` with no relative map,
``--rgb-dir`` / ``--sparse-dir`` / ``--gt-dir``, ``--kitti-crop``, ``--frames N`` and ``--sample-points N --seed S``.
"""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from lightning_app.cli import main
from lightning_app.evaluate import CLASSICAL_METHODS
from oasis_modules.baselines import laplace_fill, morphological_fill, nearest_fill
from oasis_modules.data.crop import KITTI_CROP, crop_window

KITTI_DC = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti_dc"


def _scene(h: int, w: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """RGB, ground truth and sparse depth (metres) of a slanted plane: every 4th row and column is a sparse point."""
    rng = np.random.default_rng(seed)
    rows = np.arange(h, dtype=np.float32)[:, None]
    cols = np.arange(w, dtype=np.float32)[None, :]
    gt = 5.0 + 20.0 * rows / h + 3.0 * cols / w + seed
    sparse = np.zeros_like(gt)
    sparse[::4, ::4] = gt[::4, ::4]
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    return rgb, gt, sparse


def _png(path: Path, depth: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.round(depth * 256).astype(np.uint16))  # KITTI encoding: value / 256 m


def _folder(root: Path, frames: int = 2, size=(40, 56), dirs=("rgb", "sparse", "gt"), no_sparse=()) -> Path:
    """A DepthFolder of ``frames`` scenes in the sub-folders ``dirs``; the frames in ``no_sparse`` lack a sparse map."""
    rgb_dir, sparse_dir, gt_dir = dirs
    for i in range(frames):
        rgb, gt, sparse = _scene(*size, seed=i)
        (root / rgb_dir).mkdir(parents=True, exist_ok=True)
        assert cv2.imwrite(str(root / rgb_dir / f"f{i}.png"), rgb)
        _png(root / gt_dir / f"f{i}.png", gt)
        if i not in no_sparse and sparse_dir is not None:
            _png(root / sparse_dir / f"f{i}.png", sparse)
    return root


def _one_line_error(capsys, argv: list[str]) -> str:
    """The one line a user error prints; the status is 2 (argparse exits, a read error is returned)."""
    capsys.readouterr()
    try:
        code = main(argv)
    except SystemExit as exit_info:
        code = exit_info.code
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    return err[0]


# ---------------------------------------------------------------- complete: the map-free fills


@pytest.mark.parametrize(
    ("method", "fill"),
    [("laplace", laplace_fill), ("nearest", nearest_fill), ("morphological", morphological_fill)],
)
def test_complete_fills_a_frame_without_a_monocular_map(tmp_path, capsys, method, fill):
    rgb, gt, sparse = _scene(40, 56, seed=0)
    cv2.imwrite(str(tmp_path / "rgb.png"), rgb)
    _png(tmp_path / "sparse.png", sparse)
    out = tmp_path / f"{method}.png"
    argv = ["complete", "--image", str(tmp_path / "rgb.png"), "--sparse", str(tmp_path / "sparse.png")]
    assert main([*argv, "--method", method, "--out", str(out)]) == 0
    assert "no monocular map" in capsys.readouterr().out and out.with_name(f"{method}_preview.png").is_file()
    written = cv2.imread(str(out), cv2.IMREAD_UNCHANGED).astype(np.float64) / 256
    quantised = torch.from_numpy(np.round(sparse * 256) / 256).float()[None, None]
    expected = fill(quantised, d_max=100.0) if method == "morphological" else fill(quantised)
    np.testing.assert_allclose(written, expected[0, 0].clamp(0, 80).numpy(), atol=1 / 256 + 1e-6)
    assert np.abs(written - gt).mean() < 1.0  # a plane sampled every 4th pixel: every fill is close


def test_complete_method_options_are_checked_in_one_line(tmp_path, capsys):
    rgb, _, sparse = _scene(16, 20, seed=0)
    cv2.imwrite(str(tmp_path / "rgb.png"), rgb)
    _png(tmp_path / "sparse.png", sparse)
    np.save(tmp_path / "rel.npy", np.ones((16, 20), np.float32))
    argv = ["complete", "--image", str(tmp_path / "rgb.png"), "--sparse", str(tmp_path / "sparse.png"),
            "--out", str(tmp_path / "o.png")]  # fmt: skip
    err = _one_line_error(capsys, argv)  # the default, --method prior, without a map
    assert err.startswith("oasis-dc complete: error: --method prior (the default) needs a monocular map")
    assert "--method laplace" in err
    assert "needs a monocular map" in _one_line_error(capsys, [*argv, "--checkpoint", "x.ckpt"])
    err = _one_line_error(capsys, [*argv, "--method", "laplace", "--relative", str(tmp_path / "rel.npy")])
    assert "--method laplace reads no monocular map: drop --relative" in err
    assert "drop --method nearest" in _one_line_error(capsys, [*argv, "--method", "nearest", "--checkpoint", "x"])
    assert "invalid choice" in _one_line_error(capsys, [*argv, "--method", "bilateral"])


# ---------------------------------------------------------------- evaluate: no map, any layout


def test_evaluate_without_a_map_scores_only_the_classical_fills(tmp_path, capsys):
    data = _folder(tmp_path / "data")
    out = tmp_path / "eval"
    assert main(["evaluate", "--data", str(data), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    table = (out / "table.md").read_text()
    results = json.loads((out / "results.json").read_text())
    assert list(results) == list(CLASSICAL_METHODS) and all(r["frames"] == 2 for r in results.values())
    assert "no relative maps: only the classical fills, which read none, are scored" in table and table in printed
    assert "RMSE / prior" not in table  # no prior row to refer to
    err = _one_line_error(capsys, ["evaluate", "--data", str(data), "--checkpoint", "x.ckpt", "--out", str(out)])
    assert err.startswith("oasis-dc evaluate: error: --checkpoint needs relative maps")


def test_evaluate_reads_other_sub_folder_names_and_names_frames_without_a_sparse_map(tmp_path, capsys):
    data = _folder(tmp_path / "data", frames=3, dirs=("image", "velodyne_raw", "groundtruth"), no_sparse=(1,))
    out = tmp_path / "eval"
    layout = ["--rgb-dir", "image", "--sparse-dir", "velodyne_raw", "--gt-dir", "groundtruth"]
    assert main(["evaluate", "--data", str(data), *layout, "--out", str(out)]) == 0
    results = json.loads((out / "results.json").read_text())
    assert all(r["frames"] == 2 for r in results.values())
    table = (out / "table.md").read_text()
    assert "Not scored: 1 ground-truth frame(s) without a sparse map" in table and ": f1" in table
    err = _one_line_error(capsys, ["evaluate", "--data", str(data), "--out", str(out)])  # the default rgb/ is absent
    assert "rgb" in err and "not found" in err


def test_evaluate_per_frame_table_has_n_rows(tmp_path):
    data = _folder(tmp_path / "data", frames=3)
    out = tmp_path / "eval"
    assert main(["evaluate", "--data", str(data), "--frames", "2", "--out", str(out)]) == 0
    table = (out / "table.md").read_text()
    assert "Per frame: RMSE [m], the first 2 of 3 scored frame(s)" in table
    assert "| f0 | 140 |" in table and "| f1 | 140 |" in table and "| f2 |" not in table  # 10 x 14 points
    per_frame = json.loads((out / "per_frame.json").read_text())
    results = json.loads((out / "results.json").read_text())
    assert [row["key"] for row in per_frame] == ["f0", "f1", "f2"]
    for name in CLASSICAL_METHODS:  # the devkit's mean over images is the mean of the per-frame errors
        mean = np.mean([row["rmse_m"][name] for row in per_frame])
        assert mean == pytest.approx(results[name]["rmse_m"], rel=1e-6)
    assert main(["evaluate", "--data", str(data), "--out", str(out / "none")]) == 0
    assert "Per frame" not in (out / "none" / "table.md").read_text()


def test_evaluate_kitti_crop_is_the_bottom_centre_window(tmp_path, capsys):
    h, w = KITTI_CROP[0] + 8, KITTI_CROP[1] + 6
    data = _folder(tmp_path / "data", frames=1, size=(h, w))
    out = tmp_path / "eval"
    assert main(["evaluate", "--data", str(data), "--kitti-crop", "--frames", "1", "--out", str(out)]) == 0
    table = (out / "table.md").read_text()
    assert "KITTI crop 1216x352 (bottom centre)" in table
    top, left = crop_window(h, w, KITTI_CROP, "bottom")
    _, _, sparse = _scene(h, w, seed=0)
    inside = int((sparse[top : top + KITTI_CROP[0], left : left + KITTI_CROP[1]] > 0).sum())
    assert inside < int((sparse > 0).sum())
    assert json.loads((out / "per_frame.json").read_text())[0]["points"] == inside
    small = _folder(tmp_path / "small", frames=1)
    err = _one_line_error(capsys, ["evaluate", "--data", str(small), "--kitti-crop", "--out", str(out)])
    assert "crop does not fit" in err


# ---------------------------------------------------------------- evaluate: the NYUv2 protocol


def test_evaluate_samples_the_sparse_input_from_the_ground_truth(tmp_path, capsys):
    data = _folder(tmp_path / "data", frames=3, dirs=("rgb", None, "gt"))  # no sparse folder at all
    out = tmp_path / "eval"

    def run(*extra):
        assert main(["evaluate", "--data", str(data), "--sample-points", "50", "--frames", "3", *extra,
                     "--out", str(out)]) == 0  # fmt: skip
        return json.loads((out / "per_frame.json").read_text())

    first = run()
    assert [row["points"] for row in first] == [50, 50, 50]
    assert "50 points drawn from the ground truth (seed 0)" in (out / "table.md").read_text()
    assert run("--seed", "0") == first  # the default seed is 0, and the draw is reproducible
    other = run("--seed", "1")
    assert other[0]["rmse_m"] != first[0]["rmse_m"]
    assert run("--limit", "1")[0] == first[0]  # a frame's points depend on the seed and its key only
    err = _one_line_error(capsys, ["evaluate", "--data", str(data), "--seed", "1", "--out", str(out)])
    assert "--seed" in err and "needs --sample-points" in err
    err = _one_line_error(capsys, ["evaluate", "--data", str(data), "--sample-points", "0", "--out", str(out)])
    assert "--sample-points must be at least 1" in err
    err = _one_line_error(
        capsys, ["evaluate", "--data", str(data), "--sample-points", "5", "--gt-dir", "nope", "--out", str(out)]
    )
    assert "draws from the ground truth" in err


# ---------------------------------------------------------------- the real KITTI samples


@pytest.mark.skipif(not KITTI_DC.is_dir(), reason="../shared/data/kitti_dc is absent")
def test_evaluate_on_the_shared_kitti_layout(tmp_path):
    out = tmp_path / "eval"
    argv = ["evaluate", "--data", str(KITTI_DC), "--rgb-dir", "image", "--sparse-dir", "velodyne_raw",
            "--gt-dir", "groundtruth", "--kitti-crop", "--frames", "5", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    results = json.loads((out / "results.json").read_text())
    assert list(results) == list(CLASSICAL_METHODS)  # no relative maps in that folder
    assert all(r["frames"] == 2 for r in results.values()) and results["Laplace interpolation"]["rmse_m"] < 5.0
    table = (out / "table.md").read_text()
    assert "Not scored: 2 ground-truth frame(s) without a sparse map" in table  # 50 and 100 have no velodyne_raw
    assert "0000000050" in table and "0000000100" in table and "KITTI crop 1216x352" in table
    per_frame = json.loads((out / "per_frame.json").read_text())
    assert [row["key"] for row in per_frame] == ["0000000005", "0000000082"]
    assert all(row["points"] > 1000 for row in per_frame)
