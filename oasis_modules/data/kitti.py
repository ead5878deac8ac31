"""``KITTIDepthCompletion``: the KITTI depth-completion benchmark in its official layout."""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from oasis_modules.data._base import DepthCompletionDataset, Frame
from oasis_modules.data._io import (
    calib_entry,
    check_dir,
    check_root,
    read_calib,
    read_depth_png,
    read_intrinsics,
    read_rgb,
)
from oasis_modules.data.crop import KITTI_CROP
from oasis_modules.data.lidar import subsample_lidar_lines

__all__ = ["KITTI_DEPTH_SCALE", "KITTI_SPLITS", "KITTIDepthCompletion", "kitti_lidar_to_camera"]

KITTI_SPLITS = ("train", "val", "val_selection_cropped", "test")
KITTI_DEPTH_SCALE = 256.0
"""KITTI depth PNGs hold ``round(256 * metres)`` as uint16; 0 = no measurement."""

_CAMERAS = ("image_02", "image_03")
_LAYOUT = "the official KITTI depth completion layout"
_SELECTION = re.compile(
    r"^(?P<drive>\d{4}_\d{2}_\d{2}_drive_\d{4}_sync)_velodyne_raw_(?P<frame>\d+)_(?P<cam>image_0[23])$"
)


@dataclass(frozen=True)
class _Item:
    key: str
    sequence: str
    image: Path
    sparse: Path
    gt: Path | None
    intrinsics: Path | None  # a per-frame K file (depth_selection); None: from the drive's calibration
    date: str | None
    cam: str
    name: str  # the image's name for a relative-map source


def kitti_lidar_to_camera(
    cam_to_cam: dict[str, np.ndarray], velo_to_cam: dict[str, np.ndarray], cam: str = "image_02"
) -> tuple[np.ndarray, np.ndarray]:
    """The ``(4, 4)`` LiDAR-to-camera transform and the ``(3, 3)`` K of camera ``cam`` from KITTI calibration dicts.

    ``X_cam = [I | K^-1 p_4] · R_rect_00 · [R | T] · X_velo``, with ``P_rect_0c = K [I | K^-1 p_4]``: the frame in
    which ``velodyne_raw`` stores depth (``z`` of ``X_cam``) for that camera.

    Args:
        cam_to_cam: the entries of ``calib_cam_to_cam.txt`` (``R_rect_00``, ``P_rect_02``, ``P_rect_03``).
        velo_to_cam: the entries of ``calib_velo_to_cam.txt`` (``R``, ``T``).
        cam: ``"image_02"`` or ``"image_03"``.

    Returns:
        ``(lidar_to_camera, K)`` as float64 numpy arrays.

    Examples:
        >>> K = np.array([[721.5377, 0, 609.5593], [0, 721.5377, 172.854], [0, 0, 1]])
        >>> P2 = np.hstack([K, K @ [[0.06], [0.0], [0.0]]])  # camera 2 sits 6 cm right of the reference camera
        >>> cam_to_cam = {"R_rect_00": np.eye(3).ravel(), "P_rect_02": P2.ravel()}
        >>> velo_to_cam = {"R": np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]]).ravel(), "T": np.array([0, -0.08, -0.27])}
        >>> T, K2 = kitti_lidar_to_camera(cam_to_cam, velo_to_cam)
        >>> T[:3, 3].round(3).tolist(), bool(np.allclose(K2, K))
        ([0.06, -0.08, -0.27], True)

    """
    c = cam[-2:]
    P = cam_to_cam[f"P_rect_{c}"].reshape(3, 4)
    K = P[:, :3]
    offset = np.eye(4)
    offset[:3, 3] = np.linalg.solve(K, P[:, 3])
    rect = np.eye(4)
    rect[:3, :3] = cam_to_cam["R_rect_00"].reshape(3, 3)
    velo = np.eye(4)
    velo[:3, :3] = velo_to_cam["R"].reshape(3, 3)
    velo[:3, 3] = velo_to_cam["T"]
    return offset @ rect @ velo, K


class KITTIDepthCompletion(DepthCompletionDataset):
    r"""The KITTI depth-completion dataset, read from its official layout.

    ``root`` holds the benchmark's downloads and ``raw_root`` (default ``root``) the raw-data RGB images:

    .. code-block:: text

        root/data_depth_velodyne/{train,val}/<drive>/proj_depth/velodyne_raw/image_0{2,3}/<frame>.png
        root/data_depth_annotated/{train,val}/<drive>/proj_depth/groundtruth/image_0{2,3}/<frame>.png
        root/depth_selection/val_selection_cropped/{image,velodyne_raw,groundtruth_depth,intrinsics}/
            <drive>_{image,velodyne_raw,groundtruth_depth}_<frame>_image_0{2,3}.png (intrinsics: .txt, 9 numbers)
        root/depth_selection/test_depth_completion_anonymous/{image,velodyne_raw,intrinsics}/<frame>.{png,txt}
        raw_root/<date>/<drive>/image_0{2,3}/data/<frame>.png
        raw_root/<date>/calib_cam_to_cam.txt, calib_velo_to_cam.txt     (optional: K, LiDAR line subsampling)

    Depth PNGs are uint16, metres = value / 256, 0 = missing. Frames are the ``velodyne_raw`` PNGs; each must have
    its ground truth (except on ``test``, which has none: its samples carry no ``gt``) and its RGB image. ``K``
    is in every sample when the intrinsics of every frame are known: the ``intrinsics`` files of
    ``depth_selection``, or ``P_rect_0{2,3}`` of ``calib_cam_to_cam.txt`` for every date of ``train`` / ``val``.

    Args:
        root: the folder holding ``data_depth_velodyne``, ``data_depth_annotated`` and / or ``depth_selection``.
        split: ``"train"``, ``"val"``, ``"val_selection_cropped"`` (the 1000 official validation frames, already
            1216x352) or ``"test"`` (the anonymous test frames, no ground truth).
        raw_root: the folder holding the raw ``<date>/`` folders; ``None`` for ``root``.
        cameras: which cameras of ``train`` / ``val`` to read.
        crop_size: ``(h, w)`` bottom-centre crop (:data:`~oasis_modules.data.KITTI_CROP` = 352x1216), ``None`` for
            full frames (their sizes differ between dates, so batches then need a custom collation).
        lidar_lines: ``None`` (all 64 beams), or 32 / 16 (also 8, 4, 2) beams kept by
            :func:`~oasis_modules.data.subsample_lidar_lines`, to emulate a sparser sensor. Needs each frame's K
            and LiDAR-to-camera transform: the date's calibration files, or ``lidar_to_camera``.
        lidar_to_camera: ``(4, 4)`` transform used for every frame instead of the calibration files.
        relative: a relative-map source (see :class:`~oasis_modules.data.DepthCompletionDataset`); a folder of
            maps is looked up by the image's path relative to ``raw_root`` (``train`` / ``val``) or to the split's
            ``image`` folder (``depth_selection``).
        relative_space: the space of ``relative`` (``"disparity"`` or ``"depth"``).
        anchor_filter: drop LiDAR points seen through foreground edges, see
            :class:`~oasis_modules.data.DepthCompletionDataset` (default: keep every point, as the paper).

    Raises:
        FileNotFoundError: if ``root`` or a folder of the layout is missing (the error names the folder expected), or
            a frame's ground truth, RGB image or needed calibration is missing.
        ValueError: on a bad option; at read time, for a depth PNG that is not 16-bit or sizes that differ.

    Examples:
        >>> import tempfile, pathlib, numpy as np, cv2
        >>> root = pathlib.Path(tempfile.mkdtemp())
        >>> drive = "2011_09_26_drive_0001_sync"
        >>> for sub in ("data_depth_velodyne/train/{d}/proj_depth/velodyne_raw/image_02",
        ...             "data_depth_annotated/train/{d}/proj_depth/groundtruth/image_02",
        ...             "2011_09_26/{d}/image_02/data"):
        ...     folder = root / sub.format(d=drive)
        ...     folder.mkdir(parents=True)
        ...     data = np.zeros((8, 12, 3), np.uint8) if sub.endswith("data") else np.full((8, 12), 2560, np.uint16)
        ...     _ = cv2.imwrite(str(folder / "0000000005.png"), data)
        >>> ds = KITTIDepthCompletion(root, "train", cameras=("image_02",), crop_size=(4, 8))
        >>> sample = ds[0]
        >>> sample["key"], tuple(sample["sparse"].shape), sample["gt"].max().item()
        ('2011_09_26_drive_0001_sync/image_02/0000000005', (1, 4, 8), 10.0)

    """

    def __init__(
        self,
        root: str | os.PathLike,
        split: str = "train",
        *,
        raw_root: str | os.PathLike | None = None,
        cameras: Sequence[str] = _CAMERAS,
        crop_size: tuple[int, int] | None = KITTI_CROP,
        lidar_lines: int | None = None,
        lidar_to_camera: np.ndarray | torch.Tensor | None = None,
        relative: object = None,
        relative_space: str | None = None,
        anchor_filter: object = None,
    ) -> None:
        super().__init__(relative, relative_space, crop_size, "bottom", anchor_filter)
        if split not in KITTI_SPLITS:
            raise ValueError(f"split must be one of {KITTI_SPLITS}, got {split!r}.")
        if isinstance(cameras, str) or not cameras or any(c not in _CAMERAS for c in cameras):
            raise ValueError(f"cameras must be a non-empty sequence of {_CAMERAS}, got {cameras!r}.")
        if lidar_lines is not None and (isinstance(lidar_lines, bool) or lidar_lines not in (64, 32, 16, 8, 4, 2, 1)):
            raise ValueError(f"lidar_lines must be None or a divisor of 64 (32, 16, ...), got {lidar_lines!r}.")
        self.root = check_root(root)
        self.raw_root = self.root if raw_root is None else check_root(raw_root, "raw_root")
        self.split = split
        self.cameras = tuple(cameras)
        self.lidar_lines = None if lidar_lines in (None, 64) else int(lidar_lines)
        self.lidar_to_camera = None if lidar_to_camera is None else self._check_transform(lidar_to_camera)
        items = self._index_selection() if split in ("val_selection_cropped", "test") else self._index_drives()
        self._items = items
        self.keys = [it.key for it in items]
        self.sequences = [it.sequence for it in items]
        self.has_gt = split != "test"
        self._calib: dict[str, tuple[dict, dict | None]] = {}
        if split in ("val_selection_cropped", "test"):
            self.has_intrinsics = True  # every frame has its intrinsics file (checked by the index)
        else:
            dates = sorted({it.date for it in items})
            self.has_intrinsics = all((self.raw_root / d / "calib_cam_to_cam.txt").is_file() for d in dates)
        if self.lidar_lines is not None:
            self._check_lidar_calibration(items)

    @staticmethod
    def split_folders(root: str | os.PathLike, split: str) -> tuple[Path, ...]:
        """The folders under ``root`` that ``split`` is read from (each must exist).

        ``data_depth_velodyne/<split>`` and ``data_depth_annotated/<split>`` for ``train`` and ``val``;
        ``depth_selection/val_selection_cropped`` and ``depth_selection/test_depth_completion_anonymous`` for
        ``val_selection_cropped`` and ``test``.

        Raises:
            ValueError: if ``split`` is not one of :data:`KITTI_SPLITS`.

        Examples:
            >>> [p.as_posix() for p in KITTIDepthCompletion.split_folders("kitti", "train")]
            ['kitti/data_depth_velodyne/train', 'kitti/data_depth_annotated/train']

        """
        if split not in KITTI_SPLITS:
            raise ValueError(f"split must be one of {KITTI_SPLITS}, got {split!r}.")
        root = Path(root)
        if split == "test":
            return (root / "depth_selection" / "test_depth_completion_anonymous",)
        if split == "val_selection_cropped":
            return (root / "depth_selection" / "val_selection_cropped",)
        return (root / "data_depth_velodyne" / split, root / "data_depth_annotated" / split)

    @staticmethod
    def _check_transform(T: object) -> np.ndarray:
        a = np.asarray(T.detach().cpu() if isinstance(T, torch.Tensor) else T, dtype=np.float64)
        if a.shape != (4, 4) or not np.isfinite(a).all():
            raise ValueError(f"lidar_to_camera must be a finite (4, 4) transform, got shape {a.shape}.")
        return a

    def _index_drives(self) -> list[_Item]:
        sparse_root, gt_root = (check_dir(p, _LAYOUT) for p in self.split_folders(self.root, self.split))
        items: list[_Item] = []
        drives = sorted(p.name for p in sparse_root.iterdir() if p.is_dir())
        if not drives:
            raise FileNotFoundError(f"no drive folders in {str(sparse_root)!r} ({_LAYOUT}).")
        for drive in drives:
            date = drive[:10]
            for cam in self.cameras:
                sdir = check_dir(sparse_root / drive / "proj_depth" / "velodyne_raw" / cam, _LAYOUT)
                gdir = check_dir(gt_root / drive / "proj_depth" / "groundtruth" / cam, _LAYOUT)
                idir = check_dir(
                    self.raw_root / date / drive / cam / "data",
                    "the KITTI raw RGB images; raw_root must hold the <date>/<drive>/ folders",
                )
                frames = sorted(p.name for p in sdir.iterdir() if p.suffix == ".png")
                for what, folder in (("ground truth", gdir), ("RGB image", idir)):
                    present = {p.name for p in folder.iterdir()}
                    missing = [f for f in frames if f not in present]
                    if missing:
                        raise FileNotFoundError(
                            f"{len(missing)} frame(s) of {str(sdir)!r} have no {what} in {str(folder)!r}, e.g. "
                            f"{missing[0]!r}."
                        )
                for f in frames:
                    stem = f[:-4]
                    items.append(
                        _Item(
                            key=f"{drive}/{cam}/{stem}",
                            sequence=drive,
                            image=idir / f,
                            sparse=sdir / f,
                            gt=gdir / f,
                            intrinsics=None,
                            date=date,
                            cam=cam,
                            name=f"{date}/{drive}/{cam}/data/{f}",
                        )
                    )
        return items

    def _index_selection(self) -> list[_Item]:
        test = self.split == "test"
        (base,) = (check_dir(p, _LAYOUT) for p in self.split_folders(self.root, self.split))
        folders = ("image", "velodyne_raw", "intrinsics") + (() if test else ("groundtruth_depth",))
        dirs = {name: check_dir(base / name, _LAYOUT) for name in folders}
        items: list[_Item] = []
        for sparse in sorted(p for p in dirs["velodyne_raw"].iterdir() if p.suffix == ".png"):
            if test:
                stem = sparse.stem
                image, gt, key, seq, date, cam = sparse.name, None, f"test/{stem}", "test", None, "image_02"
                intr = stem + ".txt"
            else:
                m = _SELECTION.match(sparse.stem)
                if m is None:
                    raise ValueError(
                        f"unexpected file name {sparse.name!r} in {str(dirs['velodyne_raw'])!r}: expected "
                        "<drive>_velodyne_raw_<frame>_image_0{2,3}.png."
                    )
                drive, frame, cam = m["drive"], m["frame"], m["cam"]
                image = f"{drive}_image_{frame}_{cam}.png"
                gt = dirs["groundtruth_depth"] / f"{drive}_groundtruth_depth_{frame}_{cam}.png"
                key, seq, date, intr = f"{drive}/{cam}/{frame}", drive, drive[:10], f"{drive}_image_{frame}_{cam}.txt"
            needed = [("RGB image", dirs["image"] / image), ("intrinsics", dirs["intrinsics"] / intr)]
            if gt is not None:
                needed.append(("ground truth", gt))
            for what, path in needed:
                if not path.is_file():
                    raise FileNotFoundError(f"{what} of {str(sparse)!r} not found: expected {str(path)!r}.")
            items.append(
                _Item(key, seq, dirs["image"] / image, sparse, gt, dirs["intrinsics"] / intr, date, cam, image)
            )
        if not items:
            raise FileNotFoundError(f"no PNG files in {str(dirs['velodyne_raw'])!r} ({_LAYOUT}).")
        return items

    def _check_lidar_calibration(self, items: list[_Item]) -> None:
        if self.lidar_to_camera is not None:
            if not self.has_intrinsics:
                raise FileNotFoundError(
                    f"lidar_lines={self.lidar_lines} needs every frame's K: calib_cam_to_cam.txt in each "
                    f"{str(self.raw_root)}/<date>/ folder."
                )
            return
        if any(it.date is None for it in items):
            raise ValueError(
                f"lidar_lines={self.lidar_lines} on the anonymous test split needs lidar_to_camera (its frames name "
                "no drive, so no calibration can be found)."
            )
        for date in sorted({it.date for it in items}):
            for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt"):
                path = self.raw_root / date / name
                if not path.is_file():
                    raise FileNotFoundError(
                        f"lidar_lines={self.lidar_lines} needs the KITTI calibration {str(path)!r} (from the raw "
                        "data's calibration download) or lidar_to_camera; not found."
                    )

    def _calibration(self, date: str) -> tuple[dict, dict | None]:
        if date not in self._calib:
            cam_path = self.raw_root / date / "calib_cam_to_cam.txt"
            velo_path = self.raw_root / date / "calib_velo_to_cam.txt"
            cam = read_calib(cam_path)
            for c in self.cameras:
                calib_entry(cam, f"P_rect_{c[-2:]}", 12, cam_path)
            calib_entry(cam, "R_rect_00", 9, cam_path)
            velo = None
            if velo_path.is_file():
                velo = read_calib(velo_path)
                calib_entry(velo, "R", 9, velo_path)
                calib_entry(velo, "T", 3, velo_path)
            self._calib[date] = (cam, velo)
        return self._calib[date]

    def _load(self, index: int) -> Frame:
        it = self._items[index]
        image = read_rgb(it.image)
        sparse = read_depth_png(it.sparse, KITTI_DEPTH_SCALE)
        gt = None if it.gt is None else read_depth_png(it.gt, KITTI_DEPTH_SCALE)
        K = None if it.intrinsics is None else read_intrinsics(it.intrinsics)
        T = self.lidar_to_camera
        lines = self.lidar_lines is not None
        if it.date is not None and ((K is None and self.has_intrinsics) or (lines and (K is None or T is None))):
            cam, velo = self._calibration(it.date)
            if K is None:
                K = cam[f"P_rect_{it.cam[-2:]}"].reshape(3, 4)[:, :3]
            if lines and T is None:
                T, _ = kitti_lidar_to_camera(cam, velo, it.cam)  # velo exists: checked by the constructor
        if lines and sparse.shape == image.shape[:2]:  # a size mismatch is reported by the base class
            sparse = subsample_lidar_lines(torch.from_numpy(sparse), torch.from_numpy(K), self.lidar_lines, T).numpy()
        K = K if self.has_intrinsics else None
        offset = None
        if self.anchor_filter is not None:  # the drive's own LiDAR centre in the camera frame, when calibrated
            if T is None and it.date is not None and (self.raw_root / it.date / "calib_cam_to_cam.txt").is_file():
                cam, velo = self._calibration(it.date)
                if velo is not None:
                    T, _ = kitti_lidar_to_camera(cam, velo, it.cam)
            offset = None if T is None else np.asarray(T, dtype=np.float64)[:3, 3]
        return Frame(image, sparse, gt, K, it.key, it.name, it.image, it.sparse, it.gt, lidar_offset=offset)

    def _describe(self) -> list[str]:
        parts = [f"root={str(self.root)!r}", f"split={self.split!r}"]
        if self.split in ("train", "val"):
            parts.append(f"cameras={self.cameras}")
        if self.lidar_lines is not None:
            parts.append(f"lidar_lines={self.lidar_lines}")
        return parts
