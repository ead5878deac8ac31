"""LiDAR beam labels and line subsampling, on a simulated HDL-64E and on real KITTI scans when present."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from test_data_kitti import write_calib, write_kitti_tree

from oasis_modules.data import (
    KITTIDepthCompletion,
    beam_labels,
    kitti_lidar_to_camera,
    lidar_elevations,
    subsample_lidar_lines,
)

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
K_KITTI = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])
H, W = 375, 1242


def rig(pitch_deg: float = 0.85) -> np.ndarray:
    """LiDAR-to-camera transform: Velodyne axes, a small pitch, the LiDAR 0.08 m above and 0.27 m behind the camera."""
    axes = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    a = math.radians(pitch_deg)
    pitch = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(a), -math.sin(a)], [0.0, math.sin(a), math.cos(a)]])
    T = np.eye(4)
    T[:3, :3] = pitch @ axes
    T[:3, 3] = [0.0, -0.08, -0.27]
    return T


def simulate_hdl64(T: np.ndarray, heights=(0.205, 0.12)) -> tuple[np.ndarray, np.ndarray]:
    """A 64-beam scan of a ground plane and a slanted wall, z-buffered into the camera: (depth, laser index or -1)."""
    elev = np.r_[2.0 - np.arange(32) / 3.0, -8.83 - 0.5 * np.arange(32)]
    origin_z = np.r_[np.full(32, heights[0]), np.full(32, heights[1])]
    phi, theta = np.meshgrid(np.radians(elev), np.radians(np.arange(-50.0, 50.0, 0.08)), indexing="ij")
    d = np.stack([np.cos(phi) * np.cos(theta), np.cos(phi) * np.sin(theta), np.sin(phi)], axis=-1)
    o = np.zeros(d.shape)
    o[..., 2] = origin_z[:, None]
    t_ground = np.where(d[..., 2] < 0, (-1.73 - o[..., 2]) / np.minimum(d[..., 2], -1e-9), np.inf)
    n = np.array([1.0, -0.3, 0.0])  # the wall x - 0.3 y = 14
    nd = d @ n
    t_wall = np.where(nd > 0, 14.0 / np.maximum(nd, 1e-9), np.inf)
    t = np.minimum(t_ground, t_wall)
    hit = np.isfinite(t) & (t < 80)
    pts = (o + t[..., None] * d)[hit]
    laser = np.broadcast_to(np.arange(64)[:, None], t.shape)[hit]
    cam = pts @ T[:3, :3].T + T[:3, 3]
    uvw = cam @ K_KITTI.T
    z = uvw[:, 2]
    u, v = np.round(uvw[:, 0] / z).astype(int), np.round(uvw[:, 1] / z).astype(int)
    ok = (z > 0.5) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    order = np.argsort(-z[ok])  # far first: nearer returns overwrite
    depth, ring = np.zeros((H, W)), np.full((H, W), -1)
    depth[v[ok][order], u[ok][order]] = np.round(z[ok][order] * 256) / 256  # KITTI's 1/256 m quantisation
    ring[v[ok][order], u[ok][order]] = laser[ok][order]
    return depth.astype(np.float32), ring


def visible_rank(ring: np.ndarray) -> np.ndarray:
    """The rank of each pixel's laser among the lasers seen in the image (0 = highest), -1 without a point."""
    seen = np.unique(ring[ring >= 0])
    lut = np.full(64, -1)
    lut[seen] = np.arange(seen.size)
    return np.where(ring >= 0, lut[np.maximum(ring, 0)], -1)


@pytest.fixture(scope="module")
def scan():
    T = rig()
    depth, ring = simulate_hdl64(T)
    return depth, visible_rank(ring), T


def test_beam_labels_recover_the_simulated_lasers(scan):
    depth, rank, T = scan
    labels = beam_labels(torch.from_numpy(depth), torch.from_numpy(K_KITTI), torch.from_numpy(T))[0].numpy()
    valid = depth > 0
    assert np.array_equal(labels >= 0, valid)
    assert np.mean(labels[valid] == rank[valid]) > 0.995
    # measured from the sensor origin instead of the emitters, the lasers smear into each other
    naive = beam_labels(torch.from_numpy(depth), torch.from_numpy(K_KITTI), torch.from_numpy(T), emitter_heights=(0, 0))
    assert np.mean(naive[0].numpy()[valid] == rank[valid]) < 0.9


@pytest.mark.parametrize("beams", [32, 16])
def test_subsampling_keeps_every_second_or_fourth_beam(scan, beams):
    depth, rank, T = scan
    kept = subsample_lidar_lines(torch.from_numpy(depth)[None], torch.from_numpy(K_KITTI), beams, torch.from_numpy(T))
    assert kept.shape == (1, H, W) and kept.dtype == torch.float32
    kept = kept[0].numpy()
    expected = (rank >= 0) & (rank % (64 // beams) == 0)
    assert np.mean((kept > 0) == expected) > 0.999
    assert np.array_equal(kept[kept > 0], depth[kept > 0])  # kept points keep their depth
    full = subsample_lidar_lines(torch.from_numpy(depth), torch.from_numpy(K_KITTI), 64, torch.from_numpy(T))
    assert torch.equal(full, torch.from_numpy(depth))


def test_elevation_of_a_known_point():
    K = torch.tensor([[100.0, 0.0, 50.0], [0.0, 100.0, 20.0], [0.0, 0.0, 1.0]])
    d = torch.zeros(40, 100, dtype=torch.float64)
    d[20, 90] = 10.0  # on the horizon row, 4 m to the right
    d[10, 50] = 5.0  # 10 rows above the principal point: 0.5 m up at 5 m
    idx, elev = lidar_elevations(d, K, emitter_heights=(0.1, 0.1), block_boundary=-90.0)
    assert idx.tolist() == [10 * 100 + 50, 20 * 100 + 90]
    expected = [math.degrees(math.atan2(0.5 - 0.1, 5.0)), math.degrees(math.atan2(-0.1, math.hypot(10.0, 4.0)))]
    np.testing.assert_allclose(elev.numpy(), expected, rtol=1e-12)


def test_bad_arguments():
    K = torch.eye(3)
    with pytest.raises(ValueError, match="beams must divide source_beams"):
        subsample_lidar_lines(torch.zeros(4, 4), K, beams=24)
    with pytest.raises(ValueError, match="beams must be a positive integer"):
        subsample_lidar_lines(torch.zeros(4, 4), K, beams=0)
    with pytest.raises(ValueError, match=r"K must be a finite \(3, 3\) camera matrix"):
        beam_labels(torch.zeros(4, 4), torch.zeros(3, 3))
    with pytest.raises(ValueError, match=r"lidar_to_camera must be a finite \(4, 4\)"):
        beam_labels(torch.zeros(4, 4), K, torch.eye(3))
    with pytest.raises(ValueError, match="rotation block is not orthonormal"):
        beam_labels(torch.zeros(4, 4), K, 2 * torch.eye(4))
    with pytest.raises(TypeError, match="sparse must be a floating torch.Tensor"):
        beam_labels(np.zeros((4, 4)), K)
    assert int(beam_labels(torch.zeros(1, 4, 4), K).max()) == -1  # no point, no label


def test_kitti_dataset_lidar_lines_from_the_calibration_files(tmp_path, scan):
    depth, rank, T = scan
    drive = "2011_09_26_drive_0001_sync"
    write_kitti_tree(tmp_path, drives={drive: 1}, cameras=("image_02",), size=(H, W), calib=False)
    sparse_png = tmp_path / "data_depth_velodyne/train" / drive / "proj_depth/velodyne_raw/image_02/0000000005.png"
    cv2.imwrite(str(sparse_png), np.round(depth * 256).astype(np.uint16))
    write_calib(tmp_path / "2011_09_26", K_KITTI, velo=T)
    sample = KITTIDepthCompletion(tmp_path, cameras=("image_02",), lidar_lines=16)[0]
    kept = sample["sparse"][0].numpy() > 0
    expected = ((rank >= 0) & (rank % 4 == 0))[23:, 13:1229]  # the bottom-centre crop of a 1242x375 frame
    assert np.mean(kept == expected) > 0.999 and kept.sum() > 1000


@pytest.mark.skipif(not (SHARED / "kitti_object").is_dir(), reason="real KITTI scans (../shared/data) not present")
def test_real_scans_rings_recovered_from_the_projected_map():
    """Raw KITTI scans list their points ring by ring: the ring index is known, and the labels must match it."""
    for frame in ("000000", "000001", "000002"):
        pts = np.fromfile(SHARED / f"kitti_object/velodyne/{frame}.bin", dtype=np.float32).reshape(-1, 4)[:, :3]
        az = np.arctan2(pts[:, 1], pts[:, 0])
        wraps = (az[:-1] < 0) & (az[1:] >= 0) & (np.abs(az[:-1]) < 0.5)  # a new ring starts behind the car
        ring = np.r_[0, np.cumsum(wraps)]
        assert ring.max() == 63
        calib = {}
        for line in (SHARED / f"kitti_object/calib/{frame}.txt").read_text().splitlines():
            if ":" in line:
                key, value = line.split(":", 1)
                calib[key] = np.array(value.split(), dtype=np.float64)
        P2 = calib["P2"].reshape(3, 4)
        K = P2[:, :3]
        offset, rect, velo = np.eye(4), np.eye(4), np.eye(4)
        offset[:3, 3] = np.linalg.solve(K, P2[:, 3])
        rect[:3, :3] = calib["R0_rect"].reshape(3, 3)
        velo[:3] = calib["Tr_velo_to_cam"].reshape(3, 4)
        T = offset @ rect @ velo
        img = cv2.imread(str(SHARED / f"kitti_object/image_2/{frame}.png"))
        h, w = img.shape[:2]
        cam = pts.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        uvw = cam @ K.T
        z = uvw[:, 2]
        u, v = np.round(uvw[:, 0] / z).astype(int), np.round(uvw[:, 1] / z).astype(int)
        ok = (z > 0.5) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        order = np.argsort(-z[ok])
        depth, rid = np.zeros((h, w), np.float32), np.full((h, w), -1)
        depth[v[ok][order], u[ok][order]] = z[ok][order]
        rid[v[ok][order], u[ok][order]] = ring[ok][order]
        # lasers 30 and 31 of this HDL-64E point 0.03 degrees apart: one line in the image
        rid = np.where(rid >= 31, rid - 1, rid)
        labels = beam_labels(torch.from_numpy(depth), torch.from_numpy(K), torch.from_numpy(T))[0].numpy()
        m = depth > 0
        accuracy = max(np.mean(labels[m] + shift == rid[m]) for shift in range(-3, 4))
        assert accuracy > 0.985, (frame, accuracy)  # measured 0.998, 0.998, 0.990


@pytest.mark.skipif(
    not (SHARED / "kitti_dc").is_dir(), reason="real KITTI frames (../shared/data/kitti_dc) not present"
)
def test_real_velodyne_raw_subsampled():
    """KITTI-DC's own velodyne_raw maps (2011_09_26 calibration): halves and quarters, about 45 beams in view."""
    R = np.array([7.533745e-03, -9.999714e-01, -6.166020e-04, 1.480249e-02, 7.280733e-04, -9.998902e-01,
                  9.998621e-01, 7.523790e-03, 1.480755e-02]).reshape(3, 3)  # fmt: skip
    R0 = np.array([9.999239e-01, 9.837760e-03, -7.445048e-03, -9.869795e-03, 9.999421e-01, -4.278459e-03,
                   7.402527e-03, 4.351614e-03, 9.999631e-01]).reshape(3, 3)  # fmt: skip
    P2 = np.array([[721.5377, 0, 609.5593, 44.85728], [0, 721.5377, 172.854, 0.2163791], [0, 0, 1, 0.002745884]])
    cam_to_cam = {"R_rect_00": R0.reshape(-1), "P_rect_02": P2.reshape(-1)}
    velo_to_cam = {"R": R.reshape(-1), "T": np.array([-4.069766e-03, -7.631618e-02, -2.717806e-01])}
    T, K = kitti_lidar_to_camera(cam_to_cam, velo_to_cam, "image_02")
    for frame in ("0000000005", "0000000082"):
        raw = cv2.imread(str(SHARED / f"kitti_dc/velodyne_raw/{frame}.png"), cv2.IMREAD_UNCHANGED)
        depth = torch.from_numpy(raw.astype(np.float32) / 256)
        labels = beam_labels(depth, torch.from_numpy(K), torch.from_numpy(T))
        assert 42 <= int(labels.max()) + 1 <= 47  # 46 lasers reach the image; two of them as one line
        n = int((depth > 0).sum())
        for beams, frac in ((32, 0.5), (16, 0.25)):
            kept = subsample_lidar_lines(depth, torch.from_numpy(K), beams, torch.from_numpy(T))
            assert abs(int((kept > 0).sum()) / n - frac) < 0.04
