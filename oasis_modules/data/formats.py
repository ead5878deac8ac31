"""Readers for the depth and LiDAR formats of common RGB-D data sets, each with its documented units.

| format | reader | decoding |
| --- | --- | --- |
| KITTI depth PNG | :func:`~oasis_modules.data._io.read_depth_png` | uint16 / 256 m, 0 = missing |
| KITTI Velodyne scan | :func:`read_kitti_velodyne` | float32 ``(N, 4)``: x, y, z (m), reflectance |
| KITTI object calibration | :func:`read_kitti_object_calib` | ``P0..P3`` 3x4, ``R0_rect`` 3x3, ``Tr_velo_to_cam`` 3x4 |
| any scan into an image | :func:`project_lidar` | z-buffered projection, nearest return per pixel |
| NYUv2 / ICL-NUIM PNG | ``read_depth_png(path, 1000)`` | uint16 / 1000 m |
| TUM RGB-D PNG | :func:`read_tum_depth` | uint16 / 5000 m |
| SUN RGB-D PNG | :func:`read_sun_depth` | bits rotated right by 3, then / 1000 m |
| NYUv2 raw Kinect PGM | :func:`read_nyu_raw_depth` | little-endian disparity, ``351.3 / (1092.5 - v)`` m |
| DIODE ``.npz`` | :func:`read_diode_depth` | float32 metres and a validity mask |

Every reader names the file in its errors: a missing, empty, truncated or corrupt file (the PGM header parser is
bounded by the file's length, so a cut header is an error, never a hang), a non-finite calibration entry.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from oasis_modules.data._io import check_not_empty, file_error, imread, read_depth_png, read_text

__all__ = [
    "kitti_object_velo_to_camera",
    "project_lidar",
    "read_diode_depth",
    "read_kitti_object_calib",
    "read_kitti_velodyne",
    "read_nyu_raw_depth",
    "read_sun_depth",
    "read_tum_depth",
]


def _existing(path: str | os.PathLike) -> Path:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"file {str(p)!r} does not exist.")
    return p


def read_kitti_velodyne(path: str | os.PathLike) -> np.ndarray:
    """A KITTI Velodyne scan (``.bin``): float32 ``(N, 4)``, x forward, y left, z up (m), and reflectance."""
    p = _existing(path)
    raw = np.fromfile(p, dtype=np.float32)
    if raw.size % 4:
        raise ValueError(f"{str(p)!r} holds {raw.size} float32 values, not a multiple of 4 (x, y, z, reflectance).")
    return raw.reshape(-1, 4)


def read_kitti_object_calib(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The calibration of a KITTI object frame: ``P0``..``P3`` (3x4), ``R0_rect`` (3x3), ``Tr_velo_to_cam`` (3x4).

    Every numeric entry must be finite (a NaN would project every point to nowhere); an entry that is not numbers
    is skipped unless it is one of the three needed.

    Raises:
        FileNotFoundError: if the file does not exist.
        ValueError: naming the file and the key, if ``P2``, ``R0_rect`` or ``Tr_velo_to_cam`` is missing, not
            numbers or of the wrong size, or an entry holds NaN or inf.

    """
    p = _existing(path)
    shapes = {"P2": (3, 4), "R0_rect": (3, 3), "Tr_velo_to_cam": (3, 4)}
    out: dict[str, np.ndarray] = {}
    text: dict[str, str] = {}
    for line in read_text(p, "a KITTI object calibration file").splitlines():
        if ":" not in line:
            continue
        key, values = line.split(":", 1)
        key = key.strip()
        try:
            numbers = np.array([float(v) for v in values.split()], dtype=np.float64)
        except ValueError:
            text[key] = values.strip()
            continue
        if not np.isfinite(numbers).all():
            raise ValueError(f"{str(p)!r}: {key!r} must hold finite numbers, got non-finite values {values.split()}.")
        out[key] = numbers.reshape(shapes.get(key, (3, 4))) if numbers.size in (9, 12) else numbers
    for key, shape in shapes.items():
        if key in text:
            raise ValueError(f"{str(p)!r}: {key!r} must hold {shape[0] * shape[1]} numbers, got {text[key]!r}.")
        if key not in out:
            raise ValueError(f"{str(p)!r} has no {key} entry (a KITTI object calibration file is expected).")
        if out[key].shape != shape:
            raise ValueError(
                f"{str(p)!r}: {key!r} must hold {shape[0] * shape[1]} numbers ({shape[0]}x{shape[1]}), got "
                f"{out[key].size}."
            )
    return out


def _matrix(value: object, name: str, shapes: tuple[tuple[int, int], ...] | None) -> np.ndarray:
    """``value`` as a float64 array; with ``shapes``, one of those shapes and finite, else a ``ValueError``."""
    try:
        out = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be an array of numbers, got {type(value).__name__}: {err}") from None
    if shapes is None:
        return out
    if out.shape not in shapes:
        expected = " or ".join(str(s) for s in shapes)
        raise ValueError(f"{name} must have shape {expected}, got {out.shape}.")
    if not np.isfinite(out).all():
        raise ValueError(
            f"{name} must be finite, but it holds {int((~np.isfinite(out)).sum())} NaN or infinite value(s): "
            f"{out.tolist()}."
        )
    return out


def project_lidar(
    points: np.ndarray, projection: np.ndarray, size: tuple[int, int], to_camera: np.ndarray | None = None
) -> np.ndarray:
    """Project LiDAR points into a depth image, keeping the nearest return per pixel.

    Args:
        points: ``(N, 3+)`` points in the LiDAR frame (metres; extra columns are ignored).
        projection: ``(3, 4)`` camera projection matrix ``P`` (for KITTI object frames ``P2``).
        size: ``(H, W)`` of the image.
        to_camera: ``(4, 4)`` or ``(3, 4)`` LiDAR-to-(rectified-)camera transform; for KITTI object frames
            ``[R0_rect | 0] @ [Tr_velo_to_cam; 0 0 0 1]``.

    Returns:
        ``(H, W)`` float32 depth (the third projective coordinate, metres), 0 where no point lands. A point with a
        non-finite coordinate lands nowhere.

    Raises:
        ValueError: naming the argument, if ``points`` is not ``(N, 3+)``, ``projection`` not a finite ``(3, 4)``
            matrix, ``to_camera`` not a finite ``(4, 4)`` or ``(3, 4)`` one, or ``size`` not two positive integers
            (a NaN calibration would project no point at all, silently).

    Examples:
        >>> pts = np.array([[10.0, 0.0, 0.0], [5.0, 0.0, 0.0], [-3.0, 0.0, 0.0]])  # x forward
        >>> to_cam = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1.0]])  # KITTI axes
        >>> P = np.array([[100.0, 0, 16, 0], [0, 100.0, 8, 0], [0, 0, 1, 0]])
        >>> d = project_lidar(pts, P, (16, 32), to_cam)
        >>> float(d[8, 16]), int((d > 0).sum())  # the nearer point wins; the one behind is dropped
        (5.0, 1)

    """
    pts = _matrix(points, "points", None)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points must have shape (N, 3) or (N, 3+) (x, y, z, ...), got {pts.shape}.")
    p = _matrix(projection, "projection", ((3, 4),))
    if (
        not isinstance(size, (tuple, list))
        or len(size) != 2
        or not all(isinstance(n, (int, np.integer)) and not isinstance(n, bool) and n > 0 for n in size)
    ):
        raise ValueError(f"size must be (H, W), two positive integers, got {size!r}.")
    pts = pts[:, :3]
    hom = np.concatenate([pts, np.ones((pts.shape[0], 1))], 1)
    if to_camera is not None:
        t = _matrix(to_camera, "to_camera", ((4, 4), (3, 4)))
        if t.shape == (3, 4):
            t = np.vstack([t, [0, 0, 0, 1.0]])
        hom = hom @ t.T
    uvw = hom @ p.T
    z = uvw[:, 2]
    front = (z > 1e-3) & np.isfinite(uvw).all(1)
    u = np.floor(uvw[front, 0] / z[front]).astype(np.int64)
    v = np.floor(uvw[front, 1] / z[front]).astype(np.int64)
    z = z[front]
    h, w = size
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    depth = np.full(h * w, np.inf)
    np.minimum.at(depth, v[inside] * w + u[inside], z[inside])
    depth[~np.isfinite(depth)] = 0.0
    return depth.reshape(h, w).astype(np.float32)


def kitti_object_velo_to_camera(calib: dict[str, np.ndarray]) -> np.ndarray:
    """``(4, 4)``: ``[R0_rect | 0] @ [Tr_velo_to_cam; 0 0 0 1]``, the Velodyne frame to the rectified camera frame."""
    r0 = np.eye(4)
    r0[:3, :3] = calib["R0_rect"]
    tr = np.vstack([calib["Tr_velo_to_cam"], [0, 0, 0, 1.0]])
    return r0 @ tr


def read_tum_depth(path: str | os.PathLike) -> np.ndarray:
    """A TUM RGB-D depth PNG: uint16 / 5000 metres, 0 = missing."""
    return read_depth_png(_existing(path), 5000.0)


def read_sun_depth(path: str | os.PathLike) -> np.ndarray:
    """A SUN RGB-D / SUN3D depth PNG: the uint16 bits rotated right by 3 (``(v >> 3) | (v << 13)``), then mm."""
    p = _existing(path)
    raw = imread(p)  # names the file if it is empty or undecodable
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise ValueError(
            f"{str(p)!r} must be a 16-bit single-channel PNG (SUN RGB-D depth), got {raw.dtype} of shape {raw.shape}."
        )
    rotated = (raw >> 3) | (raw << 13)
    return rotated.astype(np.float32) / 1000.0


def _pnm_header(data: bytes, source: str, count: int = 4) -> tuple[list[bytes], int]:
    """The first ``count`` header fields of a PNM file (``P5 width height maxval``) and where its payload starts.

    Fields are separated by whitespace; a ``#`` starts a comment that runs to the end of the line. Every step moves
    forward and stops at the end of ``data``, so an empty or cut header is a ``ValueError`` naming ``source``, never
    an endless loop. The payload starts after the single whitespace byte that ends the last field.
    """
    fields: list[bytes] = []
    pos, end = 0, len(data)
    while len(fields) < count:
        while pos < end and data[pos : pos + 1].isspace():
            pos += 1
        if pos < end and data[pos : pos + 1] == b"#":
            newline = data.find(b"\n", pos)
            pos = end if newline < 0 else newline + 1
            continue
        if pos >= end:
            break
        start = pos
        while pos < end and not data[pos : pos + 1].isspace():
            pos += 1
        fields.append(data[start:pos])
    if len(fields) < count:
        raise ValueError(
            f"{source} has a truncated PGM header: the file ends after {len(fields)} of the {count} header fields "
            f"(magic, width, height, maxval): {fields!r}."
        )
    if pos >= end:
        raise ValueError(f"{source} is truncated: the file ends right after the PGM header {fields!r}, with no pixels.")
    return fields, pos + 1


def read_nyu_raw_depth(path: str | os.PathLike) -> np.ndarray:
    """A raw NYUv2 Kinect dump (``.pgm``): little-endian 11-bit disparity, ``351.3 / (1092.5 - v)`` metres.

    The header says 16-bit (big-endian by the PGM specification) but the payload is little-endian. The value 2047
    means no return and decodes to 0. The map is in the depth camera's frame, not registered to the RGB.

    Raises:
        FileNotFoundError: if the file does not exist.
        ValueError: naming the file, if it is empty, its header is cut or not a 16-bit binary PGM, or its pixel
            data is shorter or longer than the header says (both sizes in the message).

    """
    p = _existing(path)
    check_not_empty(p, "a 16-bit binary PGM (NYUv2 raw depth)")
    data = p.read_bytes()
    fields, pos = _pnm_header(data, repr(str(p)))
    try:
        w, h, maxval = int(fields[1]), int(fields[2]), int(fields[3])
    except ValueError:
        raise ValueError(
            f"{str(p)!r}: the PGM width, height and maxval must be integers, got {fields[1:]!r}."
        ) from None
    if fields[0] != b"P5" or maxval != 65535:
        raise ValueError(f"{str(p)!r} is not a 16-bit binary PGM (got {fields[0]!r}, maxval {fields[3]!r}).")
    if w < 1 or h < 1:
        raise ValueError(f"{str(p)!r}: the PGM size must be positive, got {w} x {h}.")
    size = len(data) - pos
    if size < 2 * w * h:
        raise ValueError(
            f"{str(p)!r} is truncated: {size} bytes of pixel data for a {w} x {h} 16-bit image (expected {2 * w * h})."
        )
    if size > 2 * w * h:  # another size than the header says: a wrong header, or two files in one
        raise ValueError(
            f"{str(p)!r} holds {size} bytes of pixel data, {size - 2 * w * h} more than its header's {w} x {h} 16-bit "
            f"image (expected {2 * w * h}): the header does not describe the file."
        )
    raw = np.frombuffer(data, dtype="<u2", count=w * h, offset=pos).reshape(h, w).astype(np.float64)
    depth = np.where(raw < 2047, 351.3 / (1092.5 - raw), 0.0)
    return np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)


def read_diode_depth(path: str | os.PathLike) -> np.ndarray:
    """A DIODE depth map repacked as ``.npz`` (``depth`` metres, ``mask`` 0/1): depth where valid, 0 elsewhere.

    The mask must always be applied: DIODE stores values (up to hundreds of metres) where the scanner saw nothing.
    """
    p = _existing(path)
    check_not_empty(p, "a DIODE .npz with 'depth' and 'mask'")
    try:
        with np.load(p, allow_pickle=False) as f:
            keys = sorted(f.keys())
            if "depth" in keys and "mask" in keys:
                depth, mask = np.squeeze(f["depth"]).astype(np.float32), np.squeeze(f["mask"]).astype(bool)
    except Exception as err:  # noqa: BLE001 - zipfile, zlib, numpy and OS errors, re-raised naming the file
        raise file_error(p, "a DIODE .npz archive", err) from err
    if "depth" not in keys or "mask" not in keys:
        raise ValueError(f"{str(p)!r} must hold 'depth' and 'mask' arrays, got {keys}.")
    if depth.shape != mask.shape:
        raise ValueError(f"{str(p)!r}: depth {depth.shape} and mask {mask.shape} differ in shape.")
    return np.where(mask & np.isfinite(depth) & (depth > 0), depth, np.float32(0.0))
