"""KITTIDepthCompletion on tiny trees written in the official layout, and on the real frames when present."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from test_metrics import devkit_reference
from torch.utils.data import DataLoader

from oasis_modules.data import KITTI_CROP, DepthFolder, KITTIDepthCompletion, crop_window
from oasis_modules.metrics import KITTIMetrics

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti_dc"
K_TEST = np.array([[50.0, 0.0, 30.5], [0.0, 48.0, 11.25], [0.0, 0.0, 1.0]])


def rgb_of(h: int, w: int, frame: int) -> np.ndarray:
    """An RGB image whose channels encode row, column and frame (to check crops and the BGR -> RGB conversion)."""
    rows, cols = np.mgrid[0:h, 0:w]
    return np.stack([rows * 2 % 256, cols * 2 % 256, np.full_like(rows, frame)], axis=2).astype(np.uint8)


def gt_of(h: int, w: int, frame: int) -> np.ndarray:
    """uint16 ground truth encoding the pixel and frame, never 0 (metres = value / 256)."""
    rows, cols = np.mgrid[0:h, 0:w]
    return ((100 * rows + cols + 10000 * frame) % 65535 + 1).astype(np.uint16)


def write_calib(folder: Path, K: np.ndarray, velo: np.ndarray | None = None) -> None:
    """calib_cam_to_cam.txt (identity R_rect_00, P_rect_0{2,3} = [K | 0]) and optionally calib_velo_to_cam.txt."""
    P = np.hstack([K, np.zeros((3, 1))]).reshape(-1)
    lines = ["calib_time: 09-Jan-2012 13:57:47", "R_rect_00: " + " ".join(["1 0 0 0 1 0 0 0 1"])]
    lines += [f"P_rect_0{c}: " + " ".join(f"{v:.12e}" for v in P) for c in (2, 3)]
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "calib_cam_to_cam.txt").write_text("\n".join(lines) + "\n")
    if velo is not None:
        R, T = velo[:3, :3].reshape(-1), velo[:3, 3]
        text = f"calib_time: 15-Mar-2012 11:37:16\nR: {' '.join(map(str, R))}\nT: {' '.join(map(str, T))}\n"
        (folder / "calib_velo_to_cam.txt").write_text(text)


def write_kitti_tree(
    root: Path,
    split: str = "train",
    drives: dict[str, int] | None = None,
    cameras: tuple[str, ...] = ("image_02", "image_03"),
    size: tuple[int, int] = (24, 62),
    calib: bool = True,
    first_frame: int = 5,
) -> Path:
    """A tiny KITTI-DC tree: data_depth_velodyne, data_depth_annotated and raw <date>/<drive>/<cam>/data."""
    drives = drives or {"2011_09_26_drive_0001_sync": 3, "2011_09_28_drive_0002_sync": 2}
    h, w = size
    for drive, count in drives.items():
        date = drive[:10]
        for cam in cameras:
            sdir = root / "data_depth_velodyne" / split / drive / "proj_depth" / "velodyne_raw" / cam
            gdir = root / "data_depth_annotated" / split / drive / "proj_depth" / "groundtruth" / cam
            idir = root / date / drive / cam / "data"
            for d in (sdir, gdir, idir):
                d.mkdir(parents=True, exist_ok=True)
            for i in range(first_frame, first_frame + count):
                gt = gt_of(h, w, i)
                sparse = np.where((np.arange(h)[:, None] % 3 == 0), gt, 0).astype(np.uint16)
                cv2.imwrite(str(gdir / f"{i:010d}.png"), gt)
                cv2.imwrite(str(sdir / f"{i:010d}.png"), sparse)
                cv2.imwrite(str(idir / f"{i:010d}.png"), rgb_of(h, w, i)[..., ::-1])  # cv2 writes BGR
        if calib:
            write_calib(root / date, K_TEST)
    return root


def write_selection_tree(root: Path, test: bool = False, size=(16, 40)) -> Path:
    """depth_selection/val_selection_cropped (or the anonymous test set) with two frames."""
    base = root / "depth_selection" / ("test_depth_completion_anonymous" if test else "val_selection_cropped")
    folders = ["image", "velodyne_raw", "intrinsics"] + ([] if test else ["groundtruth_depth"])
    for f in folders:
        (base / f).mkdir(parents=True)
    h, w = size
    for n, (drive, frame, cam) in enumerate(
        [
            ("2011_09_26_drive_0002_sync", "0000000005", "image_02"),
            ("2011_10_03_drive_0047_sync", "0000000791", "image_03"),
        ]
    ):
        stem = f"{n:010d}" if test else None
        gt = gt_of(h, w, n)
        K = K_TEST + np.array([[0, 0, n], [0, 0, 0], [0, 0, 0]])
        names = {
            "image": f"{stem}.png" if test else f"{drive}_image_{frame}_{cam}.png",
            "velodyne_raw": f"{stem}.png" if test else f"{drive}_velodyne_raw_{frame}_{cam}.png",
            "groundtruth_depth": f"{drive}_groundtruth_depth_{frame}_{cam}.png",
            "intrinsics": f"{stem}.txt" if test else f"{drive}_image_{frame}_{cam}.txt",
        }
        cv2.imwrite(str(base / "image" / names["image"]), rgb_of(h, w, n)[..., ::-1])
        cv2.imwrite(str(base / "velodyne_raw" / names["velodyne_raw"]), np.where(gt % 7 == 0, gt, 0).astype(np.uint16))
        if not test:
            cv2.imwrite(str(base / "groundtruth_depth" / names["groundtruth_depth"]), gt)
        (base / "intrinsics" / names["intrinsics"]).write_text(" ".join(f"{v:.6f}" for v in K.reshape(-1)) + "\n")
    return root


def test_train_split_index_and_samples(tmp_path):
    write_kitti_tree(tmp_path)
    ds = KITTIDepthCompletion(tmp_path, "train", crop_size=(16, 48))
    assert len(ds) == 2 * (3 + 2)
    assert ds.keys[0] == "2011_09_26_drive_0001_sync/image_02/0000000005"
    assert ds.keys[3] == "2011_09_26_drive_0001_sync/image_03/0000000005"
    assert ds.sequences.count("2011_09_28_drive_0002_sync") == 4
    assert ds.has_intrinsics and ds.has_gt
    s = ds[ds.index_of("2011_09_26_drive_0001_sync/image_02/0000000006")]
    assert set(s) == {"image", "sparse", "gt", "K", "key"}
    assert s["image"].shape == (3, 16, 48) and s["image"].dtype == torch.float32
    assert s["sparse"].shape == s["gt"].shape == (1, 16, 48) and s["gt"].dtype == torch.float32
    top, left = 24 - 16, (62 - 48) // 2  # bottom-centre crop
    rows, cols = np.mgrid[top : top + 16, left : left + 48]
    torch.testing.assert_close(s["gt"][0].numpy() * 256, gt_of(24, 62, 6)[top:, left : left + 48].astype(np.float32))
    assert s["gt"][0, 0, 0].item() * 256 == 100 * rows[0, 0] + cols[0, 0] + 60000 + 1
    torch.testing.assert_close(
        s["image"].numpy() * 255, rgb_of(24, 62, 6)[top:, left : left + 48].transpose(2, 0, 1).astype(np.float32)
    )
    assert torch.all((s["sparse"] == 0) | (s["sparse"] == s["gt"])) and (s["sparse"] > 0).float().mean() > 0.3
    K = s["K"].numpy()
    np.testing.assert_allclose(K[:2, 2], K_TEST[:2, 2] - [left, top], rtol=1e-6)
    np.testing.assert_allclose(K[[0, 1], [0, 1]], K_TEST[[0, 1], [0, 1]])


def test_default_collation_and_kitti_crop_convention(tmp_path):
    write_kitti_tree(tmp_path, drives={"2011_09_26_drive_0001_sync": 2}, cameras=("image_02",), size=(375, 1242))
    ds = KITTIDepthCompletion(tmp_path, "train", cameras=("image_02",))
    batch = next(iter(DataLoader(ds, batch_size=2)))
    assert batch["image"].shape == (2, 3, *KITTI_CROP) and batch["K"].shape == (2, 3, 3)
    assert batch["key"] == list(ds.keys)
    # the crop is rows 23..374 and columns 13..1228 of a 1242x375 frame
    assert crop_window(375, 1242, KITTI_CROP) == (23, 13)
    expected = gt_of(375, 1242, 5)[23:, 13:1229].astype(np.float32) / 256
    assert torch.equal(batch["gt"][0, 0], torch.from_numpy(expected))
    np.testing.assert_allclose(batch["K"][0, :2, 2].numpy(), K_TEST[:2, 2] - [13, 23], rtol=1e-6)


def test_full_frames_and_missing_calibration(tmp_path):
    write_kitti_tree(tmp_path, calib=False, cameras=("image_02",))
    ds = KITTIDepthCompletion(tmp_path, "train", crop_size=None, cameras=("image_02",))
    s = ds[0]
    assert s["gt"].shape == (1, 24, 62) and "K" not in s and not ds.has_intrinsics
    with pytest.raises(FileNotFoundError, match=r"lidar_lines=32 needs the KITTI calibration .*calib_cam_to_cam.txt"):
        KITTIDepthCompletion(tmp_path, "train", lidar_lines=32, cameras=("image_02",))


def test_raw_root_apart_from_root(tmp_path):
    write_kitti_tree(tmp_path / "bench", cameras=("image_02",))
    (tmp_path / "raw").mkdir()
    for date in ("2011_09_26", "2011_09_28"):
        (tmp_path / "bench" / date).rename(tmp_path / "raw" / date)
    with pytest.raises(FileNotFoundError, match=r"expected folder .*2011_09_26_drive_0001_sync/image_02/data"):
        KITTIDepthCompletion(tmp_path / "bench", cameras=("image_02",))
    ds = KITTIDepthCompletion(tmp_path / "bench", raw_root=tmp_path / "raw", cameras=("image_02",), crop_size=None)
    assert len(ds) == 5 and ds.has_intrinsics


def test_val_selection_cropped(tmp_path):
    write_selection_tree(tmp_path)
    ds = KITTIDepthCompletion(tmp_path, "val_selection_cropped", crop_size=None)
    assert ds.keys == [
        "2011_09_26_drive_0002_sync/image_02/0000000005",
        "2011_10_03_drive_0047_sync/image_03/0000000791",
    ]
    assert ds.sequences == ["2011_09_26_drive_0002_sync", "2011_10_03_drive_0047_sync"]
    s = ds[1]
    np.testing.assert_allclose(s["K"].numpy(), K_TEST + [[0, 0, 1], [0, 0, 0], [0, 0, 0]], rtol=1e-6)
    assert np.array_equal(s["gt"][0].numpy() * 256, gt_of(16, 40, 1).astype(np.float32))
    assert ds.has_gt


def test_test_split_has_no_ground_truth(tmp_path):
    write_selection_tree(tmp_path, test=True)
    ds = KITTIDepthCompletion(tmp_path, "test", crop_size=None)
    s = ds[0]
    assert ds.keys == ["test/0000000000", "test/0000000001"] and not ds.has_gt
    assert "gt" not in s and set(s) == {"image", "sparse", "K", "key"}
    with pytest.raises(ValueError, match="anonymous test split needs lidar_to_camera"):
        KITTIDepthCompletion(tmp_path, "test", lidar_lines=16)


def test_layout_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"root .*nowhere.* does not exist"):
        KITTIDepthCompletion(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match=r"expected folder .*data_depth_velodyne/train.*official KITTI"):
        KITTIDepthCompletion(tmp_path)
    with pytest.raises(FileNotFoundError, match=r"expected folder .*depth_selection/val_selection_cropped"):
        KITTIDepthCompletion(tmp_path, "val_selection_cropped")
    with pytest.raises(ValueError, match="split must be one of"):
        KITTIDepthCompletion(tmp_path, "training")
    with pytest.raises(ValueError, match="cameras must be"):
        KITTIDepthCompletion(tmp_path, cameras="image_02")
    with pytest.raises(ValueError, match="lidar_lines must be"):
        KITTIDepthCompletion(tmp_path, lidar_lines=48)


def test_missing_files_and_bad_pngs(tmp_path):
    write_kitti_tree(tmp_path, drives={"2011_09_26_drive_0001_sync": 2}, cameras=("image_02",))
    drive = "2011_09_26_drive_0001_sync"
    gt = tmp_path / "data_depth_annotated/train" / drive / "proj_depth/groundtruth/image_02/0000000006.png"
    rgb = tmp_path / "2011_09_26" / drive / "image_02/data/0000000005.png"
    sparse = tmp_path / "data_depth_velodyne/train" / drive / "proj_depth/velodyne_raw/image_02/0000000005.png"
    gt.rename(gt.with_suffix(".bak"))
    with pytest.raises(FileNotFoundError, match=r"1 frame\(s\) of .* have no ground truth .* '0000000006.png'"):
        KITTIDepthCompletion(tmp_path, cameras=("image_02",))
    gt.with_suffix(".bak").rename(gt)
    rgb.unlink()
    with pytest.raises(FileNotFoundError, match="have no RGB image"):
        KITTIDepthCompletion(tmp_path, cameras=("image_02",))
    cv2.imwrite(str(rgb), np.zeros((24, 60, 3), np.uint8))  # 2 px narrower than the depth maps
    ds = KITTIDepthCompletion(tmp_path, cameras=("image_02",), crop_size=None)
    with pytest.raises(ValueError, match=r"sparse depth of .* is 62x24 \(WxH\) but its image .* is 60x24"):
        ds[0]
    cv2.imwrite(str(sparse), np.zeros((24, 62), np.uint8))
    cv2.imwrite(str(rgb), np.zeros((24, 62, 3), np.uint8))
    with pytest.raises(
        ValueError, match=r"depth PNG .*0000000005.png.* must be 16-bit single-channel \(uint16\), got uint8"
    ):
        ds[0]
    with pytest.raises(ValueError, match=r"a 70x20 \(WxH\) crop does not fit in a 62x24 image"):
        KITTIDepthCompletion(tmp_path, cameras=("image_02",), crop_size=(20, 70))[1]
    with pytest.raises(IndexError, match="out of range"):
        ds[2]


@pytest.mark.skipif(not SHARED.is_dir(), reason="real KITTI frames (../shared/data/kitti_dc) not present")
def test_real_frames_in_an_official_layout_of_symlinks(tmp_path):
    """The real frames, linked into the official layout (they are frames 5 and 82 of one 2011_09_26 drive)."""
    drive = "2011_09_26_drive_0001_sync"  # the drive is unconfirmed (see shared/data/README.md); the name is a label
    dirs = {
        "velodyne_raw": tmp_path / "data_depth_velodyne/val" / drive / "proj_depth/velodyne_raw/image_02",
        "groundtruth": tmp_path / "data_depth_annotated/val" / drive / "proj_depth/groundtruth/image_02",
        "image": tmp_path / "2011_09_26" / drive / "image_02/data",
    }
    for src, dst in dirs.items():
        dst.mkdir(parents=True)
        for f in ("0000000005.png", "0000000082.png"):
            (dst / f).symlink_to(SHARED / src / f)
    K = np.loadtxt(SHARED / "intrinsics.txt").reshape(3, 3)
    write_calib(tmp_path / "2011_09_26", K)
    ds = KITTIDepthCompletion(tmp_path, "val", cameras=("image_02",))
    folder = DepthFolder(SHARED, rgb_dir="image", sparse_dir="velodyne_raw", gt_dir="groundtruth",
                         crop_size=KITTI_CROP, crop_mode="bottom")  # fmt: skip
    assert len(ds) == len(folder) == 2
    preds, gts = [], []
    for a, b in zip([ds[0], ds[1]], [folder[0], folder[1]], strict=True):
        for name in ("image", "sparse", "gt", "K"):
            assert torch.equal(a[name], b[name]), name
        np.testing.assert_allclose(a["K"][:2, 2].numpy(), [596.5593, 149.854], rtol=1e-6)
        valid = a["sparse"] > 0
        assert 0.03 < valid.float().mean() < 0.06 and 4.0 < a["sparse"][valid].min() < a["sparse"].max() < 90.0
        assert 0.15 < (a["gt"] > 0).float().mean() < 0.30
        preds.append(nearest_fill(a["sparse"][0].numpy()))
        gts.append(a["gt"][0].numpy())
    metric = KITTIMetrics()
    metric.update(torch.from_numpy(np.stack(preds))[:, None], torch.from_numpy(np.stack(gts))[:, None])
    got = {k: v.item() for k, v in metric.compute().items()}
    ref = devkit_reference(preds, gts)
    for k in ref:
        assert got[k] == pytest.approx(ref[k], rel=1e-9)
    # nearest-neighbour fill of the 64-beam LiDAR: measured RMSE 1451 mm, MAE 361 mm (frames 5 and 82)
    assert 200 < got["mae_mm"] < 1000 < got["rmse_mm"] < 3000


def nearest_fill(sparse: np.ndarray) -> np.ndarray:
    """Every pixel takes the depth of the nearest LiDAR point (a crude completion, to have something to score)."""
    from scipy.ndimage import distance_transform_edt

    _, (r, c) = distance_transform_edt(sparse <= 0, return_indices=True)
    return sparse[r, c]
