"""DepthFolder on tiny folders written in the tests, relative maps of every kind, and the real KITTI folder."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from oasis_modules.data import DepthFolder
from oasis_modules.mde import PrecomputedSource, write_map

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti_dc"


def make_folder(root: Path, names=("a", "b"), size=(10, 14), gt=True, scale=1000.0) -> Path:
    """rgb/<name>.png, sparse/<name>.png (uint16, metres * scale) and gt/<name>.npy (float metres)."""
    h, w = size
    for sub in ("rgb", "sparse") + (("gt",) if gt else ()):
        (root / sub).mkdir(parents=True, exist_ok=True)
    for n, name in enumerate(names):
        (root / "rgb" / name).parent.mkdir(parents=True, exist_ok=True)
        for sub in ("sparse", "gt") if gt else ("sparse",):
            (root / sub / name).parent.mkdir(parents=True, exist_ok=True)
        rows, cols = np.mgrid[0:h, 0:w]
        depth = (1.0 + rows + cols / 100 + n).astype(np.float32)
        rgb = np.stack([rows * 10, cols * 10, np.full_like(rows, n)], axis=2).astype(np.uint8)
        cv2.imwrite(str(root / "rgb" / f"{name}.png"), rgb[..., ::-1])
        sparse = np.where(cols % 4 == 0, np.round(depth * scale), 0).astype(np.uint16)
        cv2.imwrite(str(root / "sparse" / f"{name}.png"), sparse)
        if gt:
            np.save(root / "gt" / f"{name}.npy", depth)
    return root


def test_frames_values_and_collation(tmp_path):
    make_folder(tmp_path)
    ds = DepthFolder(tmp_path, depth_scale=1000.0)
    assert ds.keys == ["a", "b"] and ds.sequences == [tmp_path.name] * 2 and ds.has_gt and not ds.has_intrinsics
    s = ds[1]
    assert set(s) == {"image", "sparse", "gt", "key"}
    rows, cols = np.mgrid[0:10, 0:14]
    np.testing.assert_allclose(s["gt"][0].numpy(), 2.0 + rows + cols / 100, rtol=1e-6)
    assert torch.equal(s["sparse"][0] > 0, torch.from_numpy(cols % 4 == 0))
    np.testing.assert_allclose(s["sparse"][0][:, ::4].numpy(), s["gt"][0][:, ::4].numpy(), atol=5e-4)  # 1 mm steps
    assert torch.equal(s["image"][0] * 255, torch.from_numpy(rows * 10.0).float())  # RGB order, not BGR
    batch = next(iter(DataLoader(ds, batch_size=2)))
    assert batch["image"].shape == (2, 3, 10, 14) and batch["key"] == ["a", "b"]


def test_nested_sequences_crops_and_intrinsics(tmp_path):
    make_folder(tmp_path, names=("seq_01/000", "seq_01/001", "seq_02/000"))
    K = np.array([[20.0, 0, 7.0], [0, 21.0, 5.0], [0, 0, 1]])
    np.savetxt(tmp_path / "intrinsics.txt", K.reshape(1, -1))
    ds = DepthFolder(tmp_path, depth_scale=1000.0, crop_size=(6, 8), crop_mode="bottom")
    assert ds.keys == ["seq_01/000", "seq_01/001", "seq_02/000"] and ds.sequences == ["seq_01", "seq_01", "seq_02"]
    s = ds[2]
    assert s["image"].shape == (3, 6, 8) and ds.has_intrinsics
    np.testing.assert_allclose(s["K"].numpy(), K - [[0, 0, 3], [0, 0, 4], [0, 0, 0]], rtol=1e-6)
    np.testing.assert_allclose(s["gt"][0, 0, 0].item(), 1.0 + 4 + 3 / 100 + 2, rtol=1e-6)
    center = DepthFolder(tmp_path, depth_scale=1000.0, crop_size=(6, 8), intrinsics=2 * K)[2]
    np.testing.assert_allclose(center["K"].numpy(), 2 * K - [[0, 0, 3], [0, 0, 2], [0, 0, 0]], rtol=1e-6)
    (tmp_path / "intrinsics.txt").unlink()
    for key in ds.keys:
        (tmp_path / "intrinsics" / key).parent.mkdir(parents=True, exist_ok=True)
        K_frame = K.copy()
        K_frame[0, 0] += 10 * int(key[-1])
        np.savetxt(tmp_path / "intrinsics" / f"{key}.txt", K_frame.reshape(1, -1))
    per_frame = DepthFolder(tmp_path, depth_scale=1000.0)
    assert [per_frame[i]["K"][0, 0].item() for i in range(3)] == [20.0, 30.0, 20.0]


def test_relative_maps_of_every_kind(tmp_path):
    make_folder(tmp_path, gt=False)
    (tmp_path / "relative").mkdir()
    full = np.random.default_rng(0).random((10, 14)).astype(np.float32)
    write_map(tmp_path / "relative" / "a.npy", full)  # the size of the image file: cropped like it
    write_map(tmp_path / "relative" / "b.npy", full[:6, :8] * 2)  # already the sample's size: used as is
    ds = DepthFolder(tmp_path, depth_scale=1000.0, crop_size=(6, 8))
    assert ds.relative_space == "disparity" and not ds.has_gt and "gt" not in ds[0]
    torch.testing.assert_close(ds[0]["relative"], torch.from_numpy(full[2:8, 3:11])[None])
    torch.testing.assert_close(ds[1]["relative"], torch.from_numpy(full[:6, :8] * 2)[None])
    write_map(tmp_path / "relative" / "b.npy", full[:7, :8])
    ds = DepthFolder(tmp_path, depth_scale=1000.0, crop_size=(6, 8))  # a new source: maps read once are cached
    with pytest.raises(ValueError, match=r"relative map of 'b' .* is 8x7 \(WxH\); expected the size of the image file"):
        ds[1]
    # a callable computes the map from the (cropped) image; 16-bit PNG maps with a scale; the space is kept
    mean = DepthFolder(tmp_path, depth_scale=1000.0, crop_size=(6, 8), relative=lambda x: x.mean(1, keepdim=True))[0]
    torch.testing.assert_close(mean["relative"], mean["image"].mean(0, keepdim=True))
    (tmp_path / "png_maps").mkdir()
    write_map(tmp_path / "png_maps" / "a.png", full, png_scale=1000)
    write_map(tmp_path / "png_maps" / "b.png", full, png_scale=1000)
    source = PrecomputedSource(tmp_path / "png_maps", suffix=".png", png_scale=1000, space="depth")
    png = DepthFolder(tmp_path, depth_scale=1000.0, relative=source)
    assert png.relative_space == "depth"
    torch.testing.assert_close(png[0]["relative"], torch.from_numpy(full)[None], atol=5e-4, rtol=0)
    (tmp_path / "relative" / "a.npy").unlink()
    with pytest.raises(FileNotFoundError, match=r"no precomputed map for image 'a.png'"):
        ds[0]


def test_errors_name_what_is_wrong(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"expected folder .*rgb' \(the DepthFolder layout"):
        DepthFolder(tmp_path)
    make_folder(tmp_path)
    with pytest.raises(ValueError, match="depth_scale must be a positive number"):
        DepthFolder(tmp_path, depth_scale=0)
    (tmp_path / "gt" / "b.npy").unlink()
    with pytest.raises(FileNotFoundError, match=r"no ground truth for .*gt/b'"):
        DepthFolder(tmp_path)
    assert len(DepthFolder(tmp_path, gt_dir=None)) == 2
    np.save(tmp_path / "gt" / "b.npy", np.ones((10, 14), np.float32))
    (tmp_path / "rgb" / "a.png").rename(tmp_path / "rgb" / "a.jpg")
    cv2.imwrite(str(tmp_path / "rgb" / "a.png"), np.zeros((10, 14, 3), np.uint8))
    with pytest.raises(ValueError, match=r"several RGB image files for .*: \['a.png', 'a.jpg'\]"):
        DepthFolder(tmp_path)
    (tmp_path / "rgb" / "a.jpg").unlink()
    np.save(tmp_path / "sparse" / "a.npy", np.ones((10, 14), np.float32))
    with pytest.raises(ValueError, match="share the name 'a'"):
        DepthFolder(tmp_path)
    (tmp_path / "sparse" / "a.npy").unlink()
    cv2.imwrite(str(tmp_path / "sparse" / "b.png"), np.ones((10, 14), np.uint8))
    ds = DepthFolder(tmp_path)
    with pytest.raises(ValueError, match=r"depth PNG .*b.png' must be 16-bit single-channel"):
        ds[1]
    cv2.imwrite(str(tmp_path / "sparse" / "b.png"), np.ones((10, 12), np.uint16))
    with pytest.raises(
        ValueError, match=r"sparse depth of 'b' \(.*b.png'\) is 12x10 \(WxH\) but its image .* is 14x10"
    ):
        ds[1]
    (tmp_path / "intrinsics.txt").write_text("1 2 3 4 5 6 7 8\n")
    with pytest.raises(ValueError, match=r"must hold 9 numbers \(K, 3x3 row-major\) or 12 \(P, 3x4\), got 8"):
        DepthFolder(tmp_path)
    with pytest.raises(ValueError, match=r"intrinsics must be a \(3, 3\) camera matrix"):
        DepthFolder(tmp_path, intrinsics=np.eye(4))
    (tmp_path / "intrinsics.txt").unlink()
    cv2.imwrite(str(tmp_path / "rgb" / "a.png"), np.zeros((10, 14), np.uint8))  # grey: repeated over RGB
    assert DepthFolder(tmp_path)[0]["image"].shape == (3, 10, 14)
    (tmp_path / "rgb" / "a.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match="could not be decoded as an image"):
        DepthFolder(tmp_path)[0]


@pytest.mark.skipif(not SHARED.is_dir(), reason="real KITTI frames (../shared/data/kitti_dc) not present")
def test_the_real_kitti_folder():
    """shared/data/kitti_dc: image/, velodyne_raw/, groundtruth/, intrinsics.txt; frames are those with LiDAR."""
    ds = DepthFolder(SHARED, rgb_dir="image", sparse_dir="velodyne_raw", gt_dir="groundtruth", depth_scale=256.0)
    assert ds.keys == ["0000000005", "0000000082"] and ds.has_intrinsics
    s = ds[0]
    assert s["image"].shape == (3, 375, 1242)
    np.testing.assert_allclose(s["K"].numpy(), [[721.5377, 0, 609.5593], [0, 721.5377, 172.854], [0, 0, 1]], rtol=1e-6)
    lidar = s["sparse"] > 0
    both = lidar & (s["gt"] > 0)
    # README: 63 % of LiDAR pixels carry GT, median difference 0, 97 % within 0.5 m
    assert 0.55 < both.sum() / lidar.sum() < 0.7
    assert ((s["sparse"] - s["gt"]).abs()[both] < 0.5).float().mean() > 0.95


# ---------------------------------------------------------------- files paired by name patterns


def _nyu_names(root: Path) -> Path:
    """Sub-folders that name the frames differently: rgb/rgb_<n>.png, sparse/<n>.png, gt/sync_depth_<n>.npy."""
    make_folder(root, names=("00000", "00050"))
    for name in ("00000", "00050"):
        (root / "rgb" / f"{name}.png").rename(root / "rgb" / f"rgb_{name}.png")
        (root / "gt" / f"{name}.npy").rename(root / "gt" / f"sync_depth_{name}.npy")
    return root


def test_name_patterns_read_what_equal_names_read(tmp_path):
    plain = DepthFolder(make_folder(tmp_path / "plain", names=("00000", "00050")), depth_scale=1000.0)
    paired = DepthFolder(_nyu_names(tmp_path / "paired"), depth_scale=1000.0, rgb_glob="rgb_*",
                         gt_glob="sync_depth_*.npy")  # fmt: skip
    assert paired.keys == plain.keys == ["00000", "00050"] and paired.unmatched_gt == []
    for a, b in zip(plain, paired, strict=True):
        for k in ("image", "sparse", "gt"):
            assert torch.equal(a[k], b[k]), k
    (tmp_path / "paired" / "relative").mkdir()
    for n, name in enumerate(("rgb_00000", "rgb_00050")):  # relative maps are named after the RGB file
        np.save(tmp_path / "paired" / "relative" / f"{name}.npy", np.full((10, 14), n + 1.0, np.float32))
    maps = DepthFolder(tmp_path / "paired", depth_scale=1000.0, rgb_glob="rgb_*", gt_glob="sync_depth_*")
    assert [float(sample["relative"].mean()) for sample in maps] == [1.0, 2.0]
    assert "rgb_glob='rgb_*'" in repr(paired) and "gt_glob='sync_depth_*.npy'" in repr(paired)
    with pytest.raises(FileNotFoundError, match=r"no RGB image for .*rgb/00000'"):  # equal names: not found
        DepthFolder(tmp_path / "paired", depth_scale=1000.0)


def test_name_patterns_name_the_missing_file_and_the_unmatched_ground_truth(tmp_path):
    root = _nyu_names(tmp_path)
    np.save(root / "gt" / "sync_depth_00100.npy", np.ones((10, 14), np.float32))  # no sparse map: not a frame
    ds = DepthFolder(root, depth_scale=1000.0, rgb_glob="rgb_*", gt_glob="sync_depth_*")
    assert ds.keys == ["00000", "00050"] and ds.unmatched_gt == ["00100"]
    (root / "gt" / "sync_depth_00050.npy").unlink()
    with pytest.raises(FileNotFoundError, match=r"no ground truth for frame '00050' .* matching 'sync_depth_\*'"):
        DepthFolder(root, depth_scale=1000.0, rgb_glob="rgb_*", gt_glob="sync_depth_*")
    with pytest.raises(FileNotFoundError, match=r"no RGB image for frame '00000' .* matching 'rgb_\*.jpg'"):
        DepthFolder(root, depth_scale=1000.0, rgb_glob="rgb_*.jpg", gt_dir=None)
    with pytest.raises(FileNotFoundError, match=r"no depth files .* matching 'x_\*'"):
        DepthFolder(root, sparse_glob="x_*")
    for bad in ("rgb", "a*b*", "seq/*", "rgb_?*"):
        with pytest.raises(ValueError, match=rf"rgb_glob must be a file name with exactly one \*.*{bad[:2]}"):
            DepthFolder(root, rgb_glob=bad)


def test_unmatched_ground_truth_without_patterns(tmp_path):
    root = make_folder(tmp_path)
    np.save(root / "gt" / "c.npy", np.ones((10, 14), np.float32))
    assert DepthFolder(root).unmatched_gt == ["c"]
    assert DepthFolder(root, gt_dir=None).unmatched_gt == []


def test_files_by_frame_pairs_names_and_refuses_ambiguity(tmp_path):
    from oasis_modules.data.folder import _files_by_frame

    for name in ("rgb_1.jpg", "rgb_2.png", "rgb_.png", "x_3.png", ".rgb_4.png"):
        (tmp_path / name).touch()
    (tmp_path / "seq").mkdir()
    (tmp_path / "seq" / "rgb_5.jpg").touch()
    found = _files_by_frame(tmp_path, "rgb_*", (".jpg", ".png"))
    assert sorted(found) == ["1", "2", "seq/5"]  # an empty name, another prefix and hidden files are left out
    assert sorted(_files_by_frame(tmp_path, "rgb_*.jpg", (".jpg", ".png"))) == ["1", "seq/5"]
    (tmp_path / "rgb_1.png").touch()
    with pytest.raises(ValueError, match="both give the frame '1'"):
        _files_by_frame(tmp_path, "rgb_*", (".jpg", ".png"))


def test_a_pattern_suffix_matches_in_any_case_and_a_nested_frame_names_its_folder(tmp_path):
    root = _nyu_names(tmp_path)
    (root / "sparse" / "00050.png").rename(root / "sparse" / "00050.PNG")
    ds = DepthFolder(root, depth_scale=1000.0, rgb_glob="rgb_*.PNG", sparse_glob="*.png", gt_glob="sync_depth_*")
    assert ds.keys == ["00000", "00050"]  # no frame dropped for its suffix's case
    (root / "sparse" / "seq_01").mkdir()
    (root / "sparse" / "00050.PNG").rename(root / "sparse" / "seq_01" / "00050.png")
    with pytest.raises(FileNotFoundError, match=r"no RGB image for frame 'seq_01/00050' .* in '.*rgb/seq_01': "):
        DepthFolder(root, depth_scale=1000.0, rgb_glob="rgb_*", gt_glob="sync_depth_*")
