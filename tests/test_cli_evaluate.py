"""``oasis-dc complete`` and ``evaluate`` without monocular weights, and ``evaluate`` on any folder layout.

``complete --method laplace|nearest|morphological``, ``evaluate`` with no relative map, ``--rgb-dir`` /
``--sparse-dir`` / ``--gt-dir``, ``--kitti-crop``, ``--frames N`` and ``--sample-points N --seed S``; the options'
checks, the messages that suggest an option, and the preview beside ``complete``'s output.
"""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from lightning_app.commands.cli import main
from lightning_app.evaluation import CLASSICAL_METHODS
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
    for mode in ("on", "geometry"):  # no LiDAR, nothing seen through: the filter is refused, naming its mode
        argv = ["evaluate", "--data", str(data), "--sample-points", "5", "--anchor-filter", mode, "--out", str(out)]
        err = _one_line_error(capsys, argv)
        assert f"--anchor-filter {mode} drops LiDAR points seen through edges; --sample-points draws none" in err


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


# ---------------------------------------------------------------- bad maps, bad counts, bad options


def _with_maps(root: Path, frames: int = 3) -> Path:
    """``_folder`` plus a relative/ folder of good maps (the scene's disparity) for every frame."""
    data = _folder(root, frames=frames)
    (data / "relative").mkdir()
    for i in range(frames):
        _, gt, _ = _scene(40, 56, seed=i)
        np.save(data / "relative" / f"f{i}.npy", (1.0 / gt).astype(np.float32))
    return data


def _spoil_maps(data: Path) -> None:
    """Frame f0's map gets one NaN, frame f2's .npy is cut short; f1 stays good."""
    bad = np.load(data / "relative" / "f0.npy")
    bad[3, 4] = np.nan
    np.save(data / "relative" / "f0.npy", bad)
    path = data / "relative" / "f2.npy"
    path.write_bytes(path.read_bytes()[:300])


def test_evaluate_skip_covers_a_nan_map_and_a_truncated_map_file(tmp_path, capsys):
    data = _with_maps(tmp_path / "data")
    _spoil_maps(data)
    out = tmp_path / "eval"
    assert main(["evaluate", "--data", str(data), "--on-error", "skip", "--out", str(out)]) == 0
    results = json.loads((out / "results.json").read_text())
    assert "Poisson prior (training-free)" in results and all(r["frames"] == 1 for r in results.values())
    table = (out / "table.md").read_text()
    assert "Skipped 2 frame(s) (--on-error skip): f0: " in table and "NaN" in table
    assert "f2: " in table and "truncated" in table and str(data / "relative" / "f2.npy") in table
    err = _one_line_error(capsys, ["evaluate", "--data", str(data), "--out", str(out)])  # stop: names the file
    assert str(data / "relative" / "f0.npy") in err and "NaN" in err


def test_evaluate_refuses_to_draw_as_many_points_as_the_ground_truth_has(tmp_path, capsys):
    data = _folder(tmp_path / "data", frames=2, dirs=("rgb", None, "gt"))  # 40 x 56 = 2240 valid pixels each
    out = tmp_path / "eval"
    argv = ["evaluate", "--data", str(data), "--out", str(out), "--sample-points"]
    err = _one_line_error(capsys, [*argv, "100000000"])
    assert "frame 'f0'" in err and "--sample-points 100000000" in err and "2240 valid ground-truth pixels" in err
    assert "2240 valid" in _one_line_error(capsys, [*argv, "2240"])
    assert not out.exists()
    assert main([*argv, "2239"]) == 0  # one pixel left out: allowed (the rule is "fewer than the valid pixels")
    err = _one_line_error(capsys, [*argv, "5000", "--on-error", "skip"])  # every frame skipped: nothing to report
    assert "no frame of" in err and "2 skipped" in err and "--sample-points 5000" in err


@pytest.mark.parametrize(
    ("extra", "expected"),
    [
        (["--limit", "0"], "--limit must be at least 1, got 0"),
        (["--frames", "0"], "--frames must be at least 1, got 0"),
        (["--depth-scale", "0"], "--depth-scale must be a positive number, got 0.0"),
        (["--depth-scale", "nan"], "--depth-scale must be a positive number, got nan"),
        (["--gt-depth-scale", "-1"], "--gt-depth-scale must be a positive number, got -1.0"),
        (["--d-max", "inf"], "--d-max must be a positive number, got inf"),
        (["--surrogate", "-1"], "--surrogate must be a number >= 0"),
        (["--rgb-glob", "rgb_"], "--rgb-glob must be a file name with exactly one *"),
        (["--gt-glob", "a*b*"], "--gt-glob must be a file name with exactly one *"),
    ],
)
def test_evaluate_option_values_are_checked_by_their_names(tmp_path, capsys, extra, expected):
    data = _folder(tmp_path / "data", frames=1)
    err = _one_line_error(capsys, ["evaluate", "--data", str(data), "--out", str(tmp_path / "eval"), *extra])
    assert expected in err and "depth_scale" not in err


def test_evaluate_out_must_be_a_folder_it_can_write(tmp_path, capsys):
    data = _folder(tmp_path / "data", frames=1)
    (tmp_path / "r.npy").write_bytes(b"x")
    err = _one_line_error(capsys, ["evaluate", "--data", str(data), "--out", str(tmp_path / "r.npy")])
    assert "--out: expected a folder" in err and "got the file" in err and "r.npy" in err
    err = _one_line_error(capsys, ["evaluate", "--data", str(data), "--out", str(tmp_path / "r.npy" / "x")])
    assert "--out: cannot write" in err and "is a file, not a folder" in err


# ---------------------------------------------------------------- files paired by a name pattern


def _nyu_layout(root: Path, frames=("00000", "00050")) -> Path:
    """The shared NYU sample's layout: rgb/rgb_<n>.jpg and depth/sync_depth_<n>.png (millimetres)."""
    (root / "rgb").mkdir(parents=True)
    for i, n in enumerate(frames):
        rgb, gt, _ = _scene(40, 56, seed=i)
        assert cv2.imwrite(str(root / "rgb" / f"rgb_{n}.jpg"), rgb)
        (root / "depth").mkdir(exist_ok=True)
        assert cv2.imwrite(str(root / "depth" / f"sync_depth_{n}.png"), np.round(gt / 10 * 1000).astype(np.uint16))
    return root


def test_evaluate_pairs_files_by_name_patterns(tmp_path, capsys):
    data = _nyu_layout(tmp_path / "nyu")
    out = tmp_path / "eval"
    base = ["evaluate", "--data", str(data), "--gt-dir", "depth", "--sample-points", "500", "--depth-scale", "1000",
            "--d-max", "10", "--frames", "2", "--out", str(out)]  # fmt: skip
    err = _one_line_error(capsys, base)  # the names differ: say which option pairs them
    assert "no RGB image for" in err and "sync_depth_00000" in err and "--rgb-glob" in err
    for globs in (["--rgb-glob", "rgb_*", "--gt-glob", "sync_depth_*"], ["--rgb-glob", "rgb_*.jpg",
                                                                         "--gt-glob", "sync_depth_*.png"]):  # fmt: skip
        assert main([*base, *globs]) == 0
        per_frame = json.loads((out / "per_frame.json").read_text())
        assert [row["key"] for row in per_frame] == ["00000", "00050"]
        assert all(row["points"] == 500 for row in per_frame)
        assert all(row["rmse_m"]["Laplace interpolation"] < 0.5 for row in per_frame)
    err = _one_line_error(capsys, [*base, "--rgb-glob", "rgb_*.png", "--gt-glob", "sync_depth_*"])
    assert "no RGB image for frame '00000'" in err and "'rgb_*.png'" in err


NYU_SAMPLE = Path(__file__).resolve().parents[2] / "shared" / "data" / "nyu_v2" / "metric3d_demo"


@pytest.mark.skipif(not NYU_SAMPLE.is_dir(), reason="../shared/data/nyu_v2 is absent")
def test_evaluate_on_the_shared_nyu_sample(tmp_path):
    out = tmp_path / "eval"
    argv = ["evaluate", "--data", str(NYU_SAMPLE), "--gt-dir", "depth", "--rgb-glob", "rgb_*", "--gt-glob",
            "sync_depth_*", "--sample-points", "500", "--depth-scale", "1000", "--d-max", "10", "--frames", "3",
            "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    per_frame = json.loads((out / "per_frame.json").read_text())
    assert [row["key"] for row in per_frame] == ["00000", "00050", "00100"]
    assert all(row["points"] == 500 for row in per_frame)
    results = json.loads((out / "results.json").read_text())
    assert list(results) == list(CLASSICAL_METHODS) and 0.1 < results["Laplace interpolation"]["rmse_m"] < 1.0


# ---------------------------------------------------------------- complete: paths and non-finite results


def _complete_inputs(tmp_path: Path) -> list[str]:
    rgb, _, sparse = _scene(16, 20, seed=0)
    cv2.imwrite(str(tmp_path / "rgb.png"), rgb)
    _png(tmp_path / "sparse.png", sparse)
    return ["complete", "--image", str(tmp_path / "rgb.png"), "--sparse", str(tmp_path / "sparse.png"),
            "--method", "laplace"]  # fmt: skip


def test_complete_names_the_option_of_a_folder_or_an_unwritable_output(tmp_path, capsys):
    argv = _complete_inputs(tmp_path)
    out = ["--out", str(tmp_path / "o.png")]
    err = _one_line_error(capsys, [*argv, *out, "--image", str(tmp_path)])
    assert err.startswith("oasis-dc complete: error: --image: expected an RGB image file, got the folder")
    err = _one_line_error(capsys, [*argv, *out, "--sparse", str(tmp_path)])
    assert "--sparse: expected a sparse-depth file" in err and "got the folder" in err
    assert "--image: expected an RGB image file, but" in _one_line_error(capsys, [*argv, *out, "--image", "nope.png"])
    err = _one_line_error(capsys, [*argv, "--out", str(tmp_path)])
    assert "--out: expected the output PNG's file name, got the folder" in err
    err = _one_line_error(capsys, [*argv, "--out", str(tmp_path / "rgb.png" / "o.png")])
    assert "--out: cannot write" in err and "is a file, not a folder" in err
    assert not list(tmp_path.glob("**/.*.tmp"))


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs /proc, a place no file can be created in")
def test_complete_names_out_not_the_hidden_temporary_when_the_write_fails(tmp_path, capsys):
    err = _one_line_error(capsys, [*_complete_inputs(tmp_path), "--out", "/proc/oasis_dc_test.png"])
    assert "--out" in err and "'/proc/oasis_dc_test.png'" in err and ".tmp" not in err


def test_complete_refuses_a_non_finite_result_and_writes_nothing(tmp_path, capsys, monkeypatch):
    import lightning_app.commands.complete as complete

    def nan_model(image, sparse, relative, **kwargs):  # what a checkpoint with NaN weights gives
        return torch.full_like(sparse, float("nan"))

    monkeypatch.setattr(complete, "complete_frame", nan_model)
    out = tmp_path / "o.png"
    err = _one_line_error(capsys, [*_complete_inputs(tmp_path), "--out", str(out)])
    assert str(out) in err and "320 NaN or infinite value(s) of 320 pixels" in err
    assert not out.exists() and not out.with_name("o_preview.png").exists()


# ---------------------------------------------------------------- the options a message suggests


def test_evaluate_on_a_folder_without_sparse_suggests_sparse_dir_or_sample_points(tmp_path, capsys):
    data = _folder(tmp_path / "d", dirs=("rgb", None, "gt"))
    line = _one_line_error(capsys, ["evaluate", "--data", str(data), "--out", str(tmp_path / "o")])
    assert "has no sparse/ folder" in line and "--sparse-dir" in line and "--sample-points" in line
    line = _one_line_error(capsys, ["evaluate", "--data", str(data), "--sparse-dir", "lidar"])
    assert "has no lidar/ folder" in line and "--sparse-dir" in line


def test_evaluate_and_complete_refuse_kind_and_max_depth_without_weights(tmp_path, capsys):
    data = _folder(tmp_path / "d")
    line = _one_line_error(capsys, ["evaluate", "--data", str(data), "--kind", "metric"])
    assert "--kind metric describes the --weights model" in line
    args = ["complete", "--image", str(data / "rgb/f0.png"), "--sparse", str(data / "sparse/f0.png")]
    line = _one_line_error(
        capsys, [*args, "--method", "laplace", "--max-depth", "20", "--out", str(tmp_path / "x.png")]
    )
    assert "--max-depth describes the --weights model" in line


def test_a_constant_relative_map_suggests_the_commands_own_option(tmp_path, capsys):
    data = _folder(tmp_path / "d")
    np.save(tmp_path / "const.npy", np.ones((40, 56), np.float32))
    args = ["complete", "--image", str(data / "rgb/f0.png"), "--sparse", str(data / "sparse/f0.png")]
    line = _one_line_error(capsys, [*args, "--relative", str(tmp_path / "const.npy"), "--out", str(tmp_path / "x.png")])
    assert "relative is constant" in line and "--method laplace" in line and "oasis_modules" not in line
    (data / "relative").mkdir()
    for i in range(2):
        np.save(data / "relative" / f"f{i}.npy", np.ones((40, 56), np.float32))
    line = _one_line_error(capsys, ["evaluate", "--data", str(data), "--out", str(tmp_path / "o")])
    assert "relative is constant" in line and "--on-error skip" in line and "oasis_modules" not in line


# ---------------------------------------------------------------- the preview file, tiny frames, empty ground truth


def test_complete_refuses_to_overwrite_an_existing_preview_without_overwrite(tmp_path, capsys, monkeypatch):
    import lightning_app.commands.complete as complete

    def no_work(*args, **kwargs):  # the refusal comes before any work
        raise AssertionError("complete_frame ran")

    out = tmp_path / "c" / "p.png"
    out.parent.mkdir()
    preview = out.with_name("p_preview.png")
    preview.write_bytes(b"the user's own file")
    monkeypatch.setattr(complete, "complete_frame", no_work)
    err = _one_line_error(capsys, [*_complete_inputs(tmp_path), "--out", str(out)])
    assert str(preview) in err and "--overwrite" in err and "exists" in err
    assert preview.read_bytes() == b"the user's own file" and not out.exists()
    monkeypatch.undo()
    assert main([*_complete_inputs(tmp_path), "--out", str(out), "--overwrite"]) == 0
    assert preview.read_bytes() != b"the user's own file"


@pytest.mark.parametrize("size", [(1, 1), (5, 1), (2, 8)])
@pytest.mark.parametrize("method", ["laplace", "nearest", "morphological"])
def test_complete_refuses_a_frame_under_3x3_naming_the_option_and_the_size(tmp_path, capsys, size, method):
    rgb, _, sparse = _scene(*size, seed=0)
    cv2.imwrite(str(tmp_path / "rgb.png"), rgb)
    _png(tmp_path / "sparse.png", sparse)
    out = tmp_path / "o.png"
    argv = ["complete", "--image", str(tmp_path / "rgb.png"), "--sparse", str(tmp_path / "sparse.png")]
    err = _one_line_error(capsys, [*argv, "--method", method, "--out", str(out)])
    assert "--image" in err and f"{size[0]}x{size[1]}" in err and "at least 3x3" in err, err
    assert not out.exists()


def test_evaluate_lists_a_frame_whose_ground_truth_is_all_zero_among_the_unscored(tmp_path, capsys):
    data = _folder(tmp_path / "d", frames=3)
    _png(data / "gt" / "f1.png", np.zeros((40, 56), np.float32))
    out = tmp_path / "o"
    assert main(["evaluate", "--data", str(data), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    line = next(x for x in printed.splitlines() if "no valid pixel" in x)
    assert "Not scored: 1 frame(s)" in line and "all zero" in line and "f1" in line and "f0" not in line
    assert "f1" in (out / "table.md").read_text()
