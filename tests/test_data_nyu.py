"""NYUv2DepthCompletion on tiny files in the preprocessed .h5 layout and the labelled MATLAB v7.3 layout."""

from __future__ import annotations

from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
import torch
from scipy.io import savemat
from torch.utils.data import DataLoader

from oasis_modules.data import NYU_INTRINSICS, NYUv2DepthCompletion, read_nyu_splits

NYU_K = np.array([[518.8579, 0.0, 325.5825], [0.0, 519.4696, 253.7362], [0.0, 0.0, 1.0]])


def frame(i: int) -> tuple[np.ndarray, np.ndarray]:
    """A 480x640 RGB frame and a depth map in metres (with a hole), both telling rows and columns apart."""
    rows, cols = np.mgrid[0:480, 0:640]
    rgb = np.stack([rows % 256, cols % 256, np.full_like(rows, 10 * i)], axis=2).astype(np.uint8)
    depth = (1.0 + rows / 100.0 + cols / 1000.0 + i).astype(np.float32)
    depth[100:140, 200:260] = 0.0  # missing
    return rgb, depth


def write_h5_layout(root: Path) -> Path:
    """<root>/train/<scene>/<frame>.h5 and <root>/val/official/<frame>.h5 with 'rgb' (3, H, W) and 'depth' (H, W)."""
    layout = {"train/bedroom_0001": [0, 1], "train/kitchen_0002": [2], "val/official": [3, 4]}
    for folder, frames in layout.items():
        (root / folder).mkdir(parents=True)
        for i in frames:
            rgb, depth = frame(i)
            with h5py.File(root / folder / f"{i:05d}.h5", "w") as f:
                f["rgb"] = rgb.transpose(2, 0, 1)
                f["depth"] = depth
    return root


def write_labeled_mat(path: Path, count: int = 5) -> Path:
    """A small nyu_depth_v2_labeled.mat: MATLAB v7.3 (HDF5 behind a 512-byte MATLAB header), arrays transposed."""
    rgbs, depths = zip(*(frame(i) for i in range(count)), strict=True)
    scenes = [f"scene_{i // 2:04d}" for i in range(count)]
    with h5py.File(path, "w", userblock_size=512) as f:
        f["images"] = np.stack(rgbs).transpose(0, 3, 2, 1)  # MATLAB 480x640x3xN read back as (N, 3, 640, 480)
        f["depths"] = np.stack(depths).transpose(0, 2, 1)  # MATLAB 480x640xN read back as (N, 640, 480)
        refs = f.create_group("#refs#")
        ref_list = []
        for i, name in enumerate(scenes):
            ds = refs.create_dataset(f"s{i}", data=np.array([ord(c) for c in name], np.uint16)[:, None])
            ds.attrs["MATLAB_class"] = np.bytes_("char")
            ref_list.append(ds.ref)
        f.create_dataset("scenes", data=np.array([ref_list], dtype=h5py.ref_dtype))  # a 1449x1 cell -> (1, N)
    header = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Mon Jan  1 00:00:00 2024 HDF5 schema 1.00 ."
    with open(path, "r+b") as fh:
        fh.write(header.ljust(116) + b"\x00" * 8 + b"\x00\x02IM")
    return path


def test_h5_layout_resize_crop_and_intrinsics(tmp_path):
    write_h5_layout(tmp_path)
    ds = NYUv2DepthCompletion(tmp_path, "train", center_crop=False)
    assert ds.keys == ["train/bedroom_0001/00000", "train/bedroom_0001/00001", "train/kitchen_0002/00002"]
    assert ds.sequences == ["train/bedroom_0001", "train/bedroom_0001", "train/kitchen_0002"]
    s = ds[1]
    rgb, depth = frame(1)
    assert s["image"].shape == (3, 240, 320) and s["gt"].shape == (1, 240, 320)
    assert torch.equal(s["gt"][0], torch.from_numpy(depth[::2, ::2]))  # nearest: every second row and column
    area = cv2.resize(rgb, (320, 240), interpolation=cv2.INTER_AREA)
    assert torch.equal(s["image"], torch.from_numpy(area).permute(2, 0, 1).float() / 255)
    np.testing.assert_allclose(
        s["K"].numpy(), [[259.42895, 0, 162.54125], [0, 259.7348, 126.6181], [0, 0, 1]], rtol=1e-6
    )
    cropped = NYUv2DepthCompletion(tmp_path, "train")[1]
    assert cropped["image"].shape == (3, 228, 304)
    assert torch.equal(cropped["gt"], s["gt"][:, 6:234, 8:312]) and torch.equal(
        cropped["image"], s["image"][:, 6:234, 8:312]
    )
    np.testing.assert_allclose(cropped["K"][:2, 2].numpy(), s["K"][:2, 2].numpy() - [8, 6], rtol=1e-6)
    assert np.allclose(NYU_INTRINSICS, NYU_K)


def test_the_papers_resolution_keeps_the_frames_as_stored(tmp_path):
    write_h5_layout(tmp_path)
    s = NYUv2DepthCompletion(tmp_path, "train", resolution="480x640")[1]
    rgb, depth = frame(1)
    assert s["image"].shape == (3, 480, 640) and s["gt"].shape == (1, 480, 640)
    assert torch.equal(s["gt"][0], torch.from_numpy(depth))  # no resize, no crop
    assert torch.equal(s["image"], torch.from_numpy(rgb).permute(2, 0, 1).float() / 255)
    np.testing.assert_allclose(s["K"].numpy(), NYU_INTRINSICS, rtol=1e-6)  # the toolbox's camera as it is
    mask = s["sparse"] > 0
    assert int(mask.sum()) == 500 and torch.equal(s["sparse"][mask], s["gt"][mask])
    assert "resolution='480x640'" in repr(NYUv2DepthCompletion(tmp_path, "train", resolution="480x640"))
    assert NYUv2DepthCompletion(tmp_path, "train", center_crop=None)[1]["gt"].shape == (1, 228, 304)  # the default
    with pytest.raises(ValueError, match=r"resolution must be one of \('240x320', '480x640'\), got '640x480'"):
        NYUv2DepthCompletion(tmp_path, "train", resolution="640x480")
    with pytest.raises(ValueError, match="center_crop crops the 240x320 frames to 228x304; resolution='480x640'"):
        NYUv2DepthCompletion(tmp_path, "train", resolution="480x640", center_crop=True)


def test_val_and_test_are_the_official_folder(tmp_path):
    write_h5_layout(tmp_path)
    val, test = NYUv2DepthCompletion(tmp_path, "val"), NYUv2DepthCompletion(tmp_path, "test")
    assert val.keys == test.keys == ["val/official/00003", "val/official/00004"]
    batch = next(iter(DataLoader(test, batch_size=2)))
    assert batch["sparse"].shape == (2, 1, 228, 304) and batch["key"] == test.keys


def test_sparse_points_fixed_by_seed(tmp_path):
    write_h5_layout(tmp_path)
    a, b = NYUv2DepthCompletion(tmp_path, "test", seed=3), NYUv2DepthCompletion(tmp_path, "test", seed=3)
    s = a[0]
    mask = s["sparse"] > 0
    assert int(mask.sum()) == 500
    assert torch.equal(s["sparse"][mask], s["gt"][mask]) and bool((s["gt"][mask] > 0).all())  # on valid GT only
    assert torch.equal(s["sparse"], a[0]["sparse"]) and torch.equal(
        s["sparse"], b[0]["sparse"]
    )  # re-read, new instance
    assert not torch.equal(s["sparse"], NYUv2DepthCompletion(tmp_path, "test", seed=4)[0]["sparse"])
    assert not torch.equal(a[0]["sparse"] > 0, a[1]["sparse"] > 0)  # frames draw their own points
    fresh = NYUv2DepthCompletion(tmp_path, "test", seed=None, num_samples=200)
    assert int((fresh[0]["sparse"] > 0).sum()) == 200
    assert not torch.equal(fresh[0]["sparse"], fresh[0]["sparse"])
    # the same points in DataLoader workers (another process, another order)
    loaded = next(iter(DataLoader(a, batch_size=2, num_workers=1, shuffle=False)))
    assert torch.equal(loaded["sparse"][0], s["sparse"])


def test_fewer_valid_pixels_than_samples(tmp_path):
    (tmp_path / "val" / "official").mkdir(parents=True)
    rgb, depth = frame(0)
    depth[:] = 0.0
    depth[0:20:2, 0:20:2] = 3.0  # 100 pixels, 25 of which survive the 2x nearest downsampling... and the crop
    with h5py.File(tmp_path / "val" / "official" / "00001.h5", "w") as f:
        f["rgb"], f["depth"] = rgb.transpose(2, 0, 1), depth
    s = NYUv2DepthCompletion(tmp_path, "test", center_crop=False)[0]
    assert int((s["sparse"] > 0).sum()) == int((s["gt"] > 0).sum()) == 100


def test_labeled_mat_with_the_official_split_file(tmp_path):
    mat = write_labeled_mat(tmp_path / "nyu_depth_v2_labeled.mat")
    savemat(tmp_path / "splits.mat", {"trainNdxs": np.array([[1], [2], [4]]), "testNdxs": np.array([[3], [5]])})
    train = NYUv2DepthCompletion(tmp_path, "train", split_file=tmp_path / "splits.mat", center_crop=False)
    test = NYUv2DepthCompletion(mat, "test", split_file=tmp_path / "splits.mat")
    assert train.layout == "mat" and train.keys == ["labeled/0001", "labeled/0002", "labeled/0004"]
    assert train.sequences == ["scene_0000", "scene_0000", "scene_0001"] and test.keys == [
        "labeled/0003",
        "labeled/0005",
    ]
    s = train[2]  # MATLAB index 4 = frame 3
    rgb, depth = frame(3)
    assert torch.equal(s["gt"][0], torch.from_numpy(depth[::2, ::2]))
    assert torch.equal(
        s["image"], torch.from_numpy(cv2.resize(rgb, (320, 240), interpolation=cv2.INTER_AREA)).permute(2, 0, 1) / 255
    )
    assert test[1]["gt"].shape == (1, 228, 304) and int((test[1]["sparse"] > 0).sum()) == 500
    got = read_nyu_splits(tmp_path / "splits.mat", count=5)
    assert got["train"].tolist() == [0, 1, 3] and got["test"].tolist() == [2, 4]


def test_split_file_errors(tmp_path):
    write_labeled_mat(tmp_path / "nyu_depth_v2_labeled.mat", count=3)
    with pytest.raises(ValueError, match=r"needs split_file: the official 795/654 split is the splits.mat"):
        NYUv2DepthCompletion(tmp_path, "train")
    savemat(tmp_path / "zero.mat", {"trainNdxs": np.array([[0], [1]]), "testNdxs": np.array([[2]])})
    zero = r"trainNdxs .* must be MATLAB 1-based indices in 1..3, but 1 of its 2 values are not: \[0\]"
    with pytest.raises(ValueError, match=zero):
        NYUv2DepthCompletion(tmp_path, "train", split_file=tmp_path / "zero.mat")
    savemat(tmp_path / "overlap.mat", {"trainNdxs": np.array([[1], [2]]), "testNdxs": np.array([[2]])})
    with pytest.raises(ValueError, match="overlap"):
        read_nyu_splits(tmp_path / "overlap.mat", count=3)
    savemat(tmp_path / "partial.mat", {"trainNdxs": np.array([[1]])})
    with pytest.raises(ValueError, match=r"must hold 'testNdxs'"):
        read_nyu_splits(tmp_path / "partial.mat")
    with pytest.raises(FileNotFoundError, match="split_file .* does not exist"):
        read_nyu_splits(tmp_path / "missing.mat")


def test_layout_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        NYUv2DepthCompletion(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match=r"expected folder .*/train' \(the preprocessed NYUv2 .h5 layout"):
        NYUv2DepthCompletion(tmp_path, "train")
    (tmp_path / "val").mkdir()
    with pytest.raises(FileNotFoundError, match="no .h5 files under"):
        NYUv2DepthCompletion(tmp_path, "val")
    with h5py.File(tmp_path / "val" / "00001.h5", "w") as f:
        f["rgb"] = np.zeros((3, 480, 640), np.uint8)
    with pytest.raises(ValueError, match=r"must hold 'rgb' and 'depth'"):
        NYUv2DepthCompletion(tmp_path, "val")[0]
    with h5py.File(tmp_path / "val" / "00001.h5", "w") as f:
        f["rgb"], f["depth"] = np.zeros((3, 240, 320), np.uint8), np.ones((240, 320), np.float32)
    with pytest.raises(ValueError, match=r"must be uint8 of 480x640x3 \(NYUv2\)"):
        NYUv2DepthCompletion(tmp_path, "val")[0]
    with h5py.File(tmp_path / "val" / "00001.h5", "w") as f:
        f["rgb"], f["depth"] = np.zeros((3, 480, 640), np.uint8), np.ones((240, 320), np.float32)
    with pytest.raises(ValueError, match=r"depth of 'val/00001' .* is \(240, 320\) but its RGB is \(480, 640\)"):
        NYUv2DepthCompletion(tmp_path, "val")[0]
    (tmp_path / "fake.mat").write_bytes(b"MATLAB 5.0 MAT-file" + b"\0" * 200)
    with pytest.raises(ValueError, match="is not a MATLAB v7.3 \\(HDF5\\) file"):
        NYUv2DepthCompletion(tmp_path / "fake.mat", split_file=tmp_path / "fake.mat")
    for bad in ({"split": "all"}, {"num_samples": 0}, {"seed": 1.5}, {"split_file": tmp_path / "x.mat"}):
        with pytest.raises(ValueError, match="split must be|num_samples must|seed must|split_file applies"):
            NYUv2DepthCompletion(tmp_path, **{"split": "val", **bad})
