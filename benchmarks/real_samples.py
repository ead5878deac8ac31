"""The real RGB-D and LiDAR samples of ``../shared/data``, decoded with their documented units, as completion tasks.

Each task is a dict of ``(1, C, H, W)`` tensors: ``image``, ``sparse`` (the input), ``gt`` (what is scored),
``relative`` (the leak-free simulated monocular map) and ``relative_oracle`` (the oracle-structure one), plus
``name``, ``set``, ``d_max`` and ``seed`` (the surrogate's). What is real and what is simulated:

* ``kitti_dc`` frames 5 and 82: real RGB, real 64-beam LiDAR (``velodyne_raw``) and real semi-dense ground truth, in
  the bottom-centre 1216x352 crop.
* ``nyu_v2`` (4 frames) and ``diode_indoor`` (2 frames): real RGB and real depth; the sparse input is 500 random valid
  pixels of that depth (the NYUv2 protocol, seeded), scored on all valid pixels. The UniDepth frame's depth is
  clipped at 10 m; those saturated pixels are not scored.
* ``kitti_object`` (3 scans): real LiDAR projected with the frame's calibration; 80 % of the projected pixels are the
  input and the other 20 % are scored (hold-out evaluation: only LiDAR-visible surfaces are scored).
* The **relative map is always simulated**: no monocular network can be run here. Both maps come from
  :func:`oasis_modules.synthetic.surrogate_relative_map` at strength 1 (the recipe ``oasis-dc evaluate --surrogate``
  uses too):

  - ``relative`` (leak-free, what every method row uses): the surrogate of a harmonic densification of the
    **sparse input**. Nothing that is scored enters it, but it also carries no structure the Laplace fill of the
    input lacks, so the Poisson prior guided by it can at best match that fill; a real monocular network would add
    the image's structure.
  - ``relative_oracle`` (an upper bound, never a method result): the surrogate of a harmonic densification of the
    **ground truth** (completed by the input where the ground truth is missing). It carries the scene's true
    structure, the way a monocular model with perfect structure would, and has seen the scored pixels.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from oasis_modules.data._io import read_depth_png, read_rgb
from oasis_modules.data.crop import KITTI_CROP, crop_window
from oasis_modules.data.formats import (
    kitti_object_velo_to_camera,
    project_lidar,
    read_diode_depth,
    read_kitti_object_calib,
    read_kitti_velodyne,
)
from oasis_modules.synthetic import surrogate_relative_map, uniform_samples

__all__ = ["SHARED", "real_tasks"]

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def _t(a: np.ndarray) -> torch.Tensor:
    t = torch.from_numpy(np.ascontiguousarray(a)).float()
    return t.permute(2, 0, 1)[None] / 255.0 if t.ndim == 3 else t[None, None]


def _maps(sparse: torch.Tensor, gt: torch.Tensor, seed: int) -> dict:
    """The leak-free map (from ``sparse`` only), the oracle-structure map (from ``gt``) and their common seed."""
    return {
        "relative": surrogate_relative_map(sparse, 1.0, seed),
        "relative_oracle": surrogate_relative_map(sparse, 1.0, seed, source="gt", gt=gt),
        "seed": seed,
    }


def _crop(a: np.ndarray) -> np.ndarray:
    top, left = crop_window(a.shape[0], a.shape[1], KITTI_CROP, mode="bottom")
    return a[top : top + KITTI_CROP[0], left : left + KITTI_CROP[1]]


def _kitti_dc(root: Path) -> list[dict]:
    out = []
    for i, frame in enumerate(("0000000005", "0000000082")):
        image = _t(_crop(read_rgb(root / "image" / f"{frame}.png")))
        sparse = _t(_crop(read_depth_png(root / "velodyne_raw" / f"{frame}.png", 256.0)))
        gt = _t(_crop(read_depth_png(root / "groundtruth" / f"{frame}.png", 256.0)))
        out.append(dict(set="kitti_dc", name=frame, image=image, sparse=sparse, gt=gt, d_max=80.0,
                        **_maps(sparse, gt, i)))  # fmt: skip
    return out


def _indoor(name: str, rgb: Path, gt: np.ndarray, d_max: float, seed: int, set_name: str) -> dict:
    gt_t = _t(gt)
    sparse = uniform_samples(gt_t, 500, seed=seed)
    return dict(set=set_name, name=name, image=_t(read_rgb(rgb)), sparse=sparse, gt=gt_t, d_max=d_max,
                **_maps(sparse, gt_t, seed))  # fmt: skip


def _nyu(root: Path) -> list[dict]:
    out = []
    for i, frame in enumerate(("00000", "00050", "00100")):
        gt = read_depth_png(root / "metric3d_demo" / "depth" / f"sync_depth_{frame}.png", 1000.0)
        out.append(_indoor(frame, root / "metric3d_demo" / "rgb" / f"rgb_{frame}.jpg", gt, 10.0, i, "nyu_v2"))
    gt = read_depth_png(root / "unidepth_demo" / "depth.png", 1000.0)
    gt = np.where(gt >= 10.0, 0.0, gt).astype(np.float32)  # clipped at 10 m: saturated, not a measurement
    out.append(_indoor("unidepth", root / "unidepth_demo" / "rgb.png", gt, 10.0, 3, "nyu_v2"))
    return out


def _diode(root: Path) -> list[dict]:
    out = []
    for i, frame in enumerate(("00019_00183_indoors_000_010", "00019_00183_indoors_000_040")):
        gt = read_diode_depth(root / f"{frame}_depth.npz")
        out.append(_indoor(frame, root / f"{frame}.png", gt, 20.0, 10 + i, "diode_indoor"))
    return out


def _kitti_object(root: Path) -> list[dict]:
    out = []
    for i, frame in enumerate(("000000", "000001", "000002")):
        rgb = read_rgb(root / "image_2" / f"{frame}.png")
        calib = read_kitti_object_calib(root / "calib" / f"{frame}.txt")
        pts = read_kitti_velodyne(root / "velodyne" / f"{frame}.bin")
        depth = project_lidar(pts, calib["P2"], rgb.shape[:2], kitti_object_velo_to_camera(calib))
        g = torch.Generator().manual_seed(100 + i)
        held = torch.rand(depth.shape, generator=g).numpy() < 0.2
        sparse = np.where(~held, depth, 0.0).astype(np.float32)
        target = np.where(held, depth, 0.0).astype(np.float32)
        sparse_t, target_t = _t(sparse), _t(target)
        out.append(dict(set="kitti_object (hold-out)", name=frame, image=_t(rgb), sparse=sparse_t, gt=target_t,
                        d_max=80.0, **_maps(sparse_t, target_t, 20 + i)))  # fmt: skip
    return out


def real_tasks(root: Path = SHARED, sets: tuple[str, ...] | None = None) -> list[dict]:
    """All tasks of the sets present under ``root`` (an absent set is skipped, an absent root gives ``[]``)."""
    makers = {"kitti_dc": _kitti_dc, "nyu_v2": _nyu, "diode_indoor": _diode, "kitti_object": _kitti_object}
    tasks: list[dict] = []
    for name, make in makers.items():
        if (sets is None or name in sets) and (root / name).is_dir():
            tasks += make(root / name)
    return tasks


if __name__ == "__main__":  # a quick look: the sets found and their sizes
    for task in real_tasks():
        print(task["set"], task["name"], tuple(task["gt"].shape[-2:]), int((task["sparse"] > 0).sum()), "inputs")
    cv2.setNumThreads(1)
