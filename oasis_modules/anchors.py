r"""Occlusion-aware anchors: find the LiDAR points that see through foreground objects.

A LiDAR mounted away from the camera centre (on KITTI 27 cm behind it, 8 cm above and 6 cm to its right) measures
background surfaces that the camera cannot see: near the edge of a foreground object, the projected point lands on
the foreground while its depth is the background's. As a hard Dirichlet value of the Poisson prior such a point
spreads a wrong depth over the foreground. :func:`trusted_anchors` marks the anchors to keep, from the sparse map
and the camera-LiDAR geometry (a KITTI-like default, or the calibration when it is known).

The test (``docs/anchors.md`` has the derivation, ``docs/results/anchors.md`` the measurements): for an anchor
:math:`q` at pixel :math:`p_q` with depth :math:`z_q`, and a nearer anchor :math:`n` (depth :math:`z_n < z_q`) in the
``window`` x ``window`` neighbourhood, the ray from the LiDAR centre :math:`b` (camera frame, metres) to :math:`q`
crosses depth :math:`z_n` at the camera pixel :math:`r`, and

.. math::

    p_q - r = -f \, \frac{z_q - z_n}{(z_q - b_z)\, z_n} \, \bigl(b_{xy} - b_z\, m_q\bigr),
    \qquad m_q = K^{-1} p_q \text{ (normalised coordinates)},

is the parallax between the two depths seen from the LiDAR. When it is at least ``min_parallax`` pixels, the
LiDAR can have seen :math:`q` past the edge of the surface :math:`n` lies on while the camera sees that surface at
:math:`p_q`; when ``min_votes`` nearer anchors (two by default: a surface seen by two returns, not one stray return)
show such a band, :math:`q` is not trusted. The threshold grows with depth (it is one on the inverse-depth difference,
:math:`1/z_n - 1/z_q`), so the ground plane's smooth depth change between neighbouring beams at 40 m (0.3 px)
passes while a point 30 m deep next to one 10 m deep (4 px) does not. A sensor at the camera centre
(``lidar_offset=None``) has no parallax: every valid anchor is trusted.

With the ``image`` (our image cue): were :math:`q` seen through, the camera would show the nearer surface at
:math:`p_q` and the background beyond :math:`r`. So :math:`q` stays an anchor when its colour (CIE Lab, 3x3 box
filter: the beam's footprint) is nearer the colour at :math:`p_q + (|p_q - r| + 2\,\text{px})\, \hat g` (past the
band of its nearest voter, :math:`\hat g` the direction to :math:`r`) than its voters' mean colour.

The mask is a selection (no gradient flows through it), computed from shifted copies of the map: batched, on the
input's device, with no host synchronisation (it fits the ``sync_free`` path and CUDA graphs). Given an image, the
public entry checks that it lies in ``[0, 1]`` in one host read, as every image the package takes is checked, except
while ``torch.compile`` traces or a CUDA graph is captured.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from oasis_modules._anchor_rule import valid_anchors
from oasis_modules._checks import check_depth_map, positive_float
from oasis_modules._image_cue import check_image, lab_colours, looks_like_background

__all__ = ["KITTI_LIDAR_OFFSET", "TrustedAnchors", "lidar_offset_from_extrinsics", "trusted_anchors"]

KITTI_LIDAR_OFFSET = (0.06, -0.08, -0.27)
"""The Velodyne's centre in the rectified frame of KITTI's left colour camera (x right, y down, z forward, metres):
27 cm behind, 8 cm above and 6 cm to the right of it (``calib_velo_to_cam.txt`` and ``P_rect_02`` of the
2011_09_26 calibration: -0.272, -0.076, +0.058)."""

DEFAULT_WINDOW = (5, 7)
"""KITTI's neighbourhood (rows, columns): one beam gap tall, one azimuth step to each side wide."""

_DEFAULT_FOCAL = 0.6
"""Without ``intrinsics``: the focal length as a fraction of the larger image side (KITTI: 721.5 px for 1216 px,
0.593; an 80 degree horizontal field of view)."""


def lidar_offset_from_extrinsics(lidar_to_camera: torch.Tensor) -> torch.Tensor:
    """The LiDAR centre in the camera frame, from a ``(..., 4, 4)`` (or ``(..., 3, 4)``) LiDAR-to-camera transform.

    It is the translation column: ``X_cam = R X_lidar + t`` maps the LiDAR origin to ``t``.

    Args:
        lidar_to_camera: the transform, e.g. the first value of :func:`oasis_modules.data.kitti_lidar_to_camera`.

    Returns:
        ``(..., 3)`` metres.

    Raises:
        ValueError: if the last two dimensions are not ``(4, 4)`` or ``(3, 4)``.

    Examples:
        >>> T = torch.eye(4)
        >>> T[:3, 3] = torch.tensor([0.06, -0.08, -0.27])
        >>> lidar_offset_from_extrinsics(T).tolist() == T[:3, 3].tolist()
        True

    """
    t = torch.as_tensor(lidar_to_camera)
    if t.ndim < 2 or tuple(t.shape[-2:]) not in ((4, 4), (3, 4)):
        raise ValueError(f"lidar_to_camera must have shape (..., 4, 4) or (..., 3, 4), got {tuple(t.shape)}.")
    return t[..., :3, 3]


def _offsets(value: object, batch: int, like: torch.Tensor) -> tuple:
    """``lidar_offset`` as 3 Python floats, or 3 ``(B, 1, 1, 1)`` tensors on ``like``'s device for a tensor.

    Python numbers stay numbers, so that a call makes no host-to-device copy (nothing to synchronise or to break a
    CUDA-graph capture); a tensor should already live on the device of ``sparse``.
    """
    if isinstance(value, torch.Tensor):
        t = value
        if not (t.shape == (3,) or (t.ndim == 2 and t.shape[-1] == 3 and t.shape[0] in (1, batch))):
            raise ValueError(f"lidar_offset must have shape (3,) or ({batch}, 3), got {tuple(t.shape)}.")
        t = t.to(like.device, like.dtype).view(-1, 3, 1, 1)
        return tuple(t[:, i : i + 1] for i in range(3))
    if isinstance(value, Sequence) and not isinstance(value, str):
        if len(value) != 3:
            raise ValueError(f"lidar_offset must have shape (3,) or ({batch}, 3), got ({len(value)},).")
        return tuple(float(v) for v in value)
    raise TypeError(f"lidar_offset must be None, 3 numbers or a (B, 3) tensor, got {type(value).__name__}.")


def _camera(intrinsics: torch.Tensor | None, batch: int, h: int, w: int, like: torch.Tensor) -> tuple:
    """fx, fy, cx, cy: ``(B, 1, 1, 1)`` tensors from ``intrinsics``, else Python floats.

    The default camera: a centred principal point and a focal length of ``_DEFAULT_FOCAL`` x max(H, W).
    """
    if intrinsics is None:
        f = _DEFAULT_FOCAL * max(h, w)
        return f, f, (w - 1) / 2, (h - 1) / 2
    if not isinstance(intrinsics, torch.Tensor):
        raise TypeError(f"intrinsics must be a (B, 3, 3) or (3, 3) tensor, got {type(intrinsics).__name__}.")
    k = intrinsics[None] if intrinsics.ndim == 2 else intrinsics
    if k.ndim != 3 or tuple(k.shape[-2:]) != (3, 3) or k.shape[0] not in (1, batch):
        raise ValueError(f"intrinsics must have shape (3, 3) or ({batch}, 3, 3), got {tuple(intrinsics.shape)}.")
    k = k.to(like.device, like.dtype)
    return tuple(k[:, i, j].view(-1, 1, 1, 1) for i, j in ((0, 0), (1, 1), (0, 2), (1, 2)))


def _window(value: object) -> tuple[int, int]:
    """``window`` as (rows, columns): an odd integer >= 3 for a square, or a pair of them."""
    pair = value if isinstance(value, (tuple, list)) and len(value) == 2 else (value, value)
    if not all(not isinstance(v, bool) and isinstance(v, int) and v >= 3 and v % 2 == 1 for v in pair):
        raise ValueError(f"window must be an odd integer >= 3 or a (rows, columns) pair of them, got {value!r}.")
    return int(pair[0]), int(pair[1])


def _votes(value: object, window: tuple[int, int]) -> int:
    most = window[0] * window[1] - 1
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= most:
        raise ValueError(f"min_votes must be an integer in [1, {most}] for a {window[0]}x{window[1]} window, got "
                         f"{value!r}.")  # fmt: skip
    return value


def trusted_anchors(
    sparse: torch.Tensor,
    *,
    window: int | tuple[int, int] = DEFAULT_WINDOW,
    min_parallax: float = 1.0,
    min_votes: int = 2,
    lidar_offset: Sequence[float] | torch.Tensor | None = KITTI_LIDAR_OFFSET,
    intrinsics: torch.Tensor | None = None,
    image: torch.Tensor | None = None,
) -> torch.Tensor:
    r"""Mark the anchors of a sparse depth map that nearer neighbours show to be seen through a foreground edge.

    An anchor is dropped when at least ``min_votes`` nearer anchors in its ``window`` neighbourhood are each so much
    nearer that the parallax between the two depths, seen from the LiDAR, is at least ``min_parallax`` pixels (the
    formula is in the module's docstring and ``docs/anchors.md``): the LiDAR may then have looked past the nearer
    surface's edge. Missing pixels (0, negative, NaN, inf) are never anchors. The defaults are KITTI's, from its
    sensor: its LiDAR offset; a window of 5 rows (inside one beam gap, 4-5 px at 721 px focal length: a taller one
    reaches the next beam, where the ground alone is several metres nearer) by 7 columns (one azimuth step of the
    HDL-64E at 10 Hz is 0.17 deg, 2.2 px, 2-3 px between the projected returns of a row: +-3 px holds the next
    return of the same beam on each side); two votes (an occluder must be seen by two returns, so one stray nearer
    return, a mixed pixel at an edge, cannot delete a point); a one-pixel band. ``docs/results/anchors.md`` says how
    they were chosen and what the other rules measured.

    With ``image`` (the image cue of the module's docstring, measured in ``docs/results/anchors.md``), a point the
    votes drop is kept where the camera sees the background at its pixel. Where the image is not finite the votes
    decide; an image on another device is copied to that of ``sparse``.

    Args:
        sparse: ``(B, 1, H, W)`` sparse depth in metres, 0 = missing.
        window: the neighbourhood: an odd size in pixels (a square), or a ``(rows, columns)`` pair of them; each
            at least 3.
        min_parallax: the smallest see-through band, in pixels, that drops an anchor.
        min_votes: how many nearer anchors of the window must each show such a band (1: any single one).
        lidar_offset: the LiDAR centre in the camera frame (x right, y down, z forward), metres: 3 numbers or a
            ``(B, 3)`` tensor (:func:`lidar_offset_from_extrinsics` reads it off a calibration). ``None``: the
            depth comes from the camera's own viewpoint (samples of a registered depth map, stereo), nothing is
            dropped.
        intrinsics: optional ``(B, 3, 3)`` or ``(3, 3)`` camera matrix of ``sparse``'s pixel grid; default a
            principal point at the image centre and a focal length of 0.6 x max(H, W) pixels.
        image: optional ``(B, 3, H, W)`` RGB in ``[0, 1]`` (or ``(B, 1, H, W)`` grey) on the grid of ``sparse``:
            the image cue. ``None``: the sparse map and the geometry alone.

    Returns:
        ``(B, 1, H, W)`` bool: the anchors to trust (a subset of the valid pixels of ``sparse``).

    Raises:
        TypeError: if ``sparse`` or ``image`` is not a floating tensor, or ``lidar_offset`` / ``intrinsics`` have the
            wrong type.
        ValueError: if a shape is wrong, ``window`` is not an odd integer >= 3 (or a pair of them), ``min_votes`` is
            not an integer between 1 and the window's size minus 1, or ``min_parallax`` is not positive.

    Shape:
        - sparse: :math:`(B, 1, H, W)`
        - image: :math:`(B, 3, H, W)` or :math:`(B, 1, H, W)`
        - output: :math:`(B, 1, H, W)`, bool

    Examples:
        >>> sparse = torch.zeros(1, 1, 9, 9)
        >>> sparse[..., ::2, ::2] = 10.0  # a plate 10 m away
        >>> sparse[..., 4, 5] = 30.0  # a return from the wall 30 m behind it, projected onto the plate
        >>> K = torch.tensor([[721.5, 0.0, 4.0], [0.0, 721.5, 4.0], [0.0, 0.0, 1.0]])  # KITTI's focal length
        >>> keep = trusted_anchors(sparse, intrinsics=K)
        >>> bool(keep[..., 4, 5]), int(keep.sum()), int((sparse > 0).sum())
        (False, 25, 26)

        With the image: the returns of a wall 30 m away above those of a plate 10 m away. Whether the wall's
        lowest row was seen past the plate's top edge depends on where the camera sees that edge:

        >>> sparse = torch.zeros(1, 1, 9, 9)
        >>> sparse[..., 0:5:2, ::2] = 30.0  # the wall's returns on rows 0, 2, 4
        >>> sparse[..., 6::2, ::2] = 10.0  # the plate's on rows 6, 8
        >>> image = torch.zeros(1, 3, 9, 9)
        >>> image[..., 5:, :] = 1.0  # the camera sees the (white) plate from row 5 down: row 4 shows the wall
        >>> row_4 = lambda keep: int(keep[..., 4, :].sum())
        >>> row_4(trusted_anchors(sparse, intrinsics=K)), row_4(trusted_anchors(sparse, intrinsics=K, image=image))
        (0, 5)
        >>> image[..., 3:, :] = 1.0  # the plate's edge on row 3: its row-4 wall returns were seen past it
        >>> row_4(trusted_anchors(sparse, intrinsics=K, image=image))
        0

    """
    check_depth_map(sparse, "sparse", min_size=1)
    if image is not None:
        image = check_image(image, sparse)
    window = _window(window)
    min_votes = _votes(min_votes, window)
    min_parallax = positive_float(min_parallax, "min_parallax")
    return _trusted(
        sparse, valid_anchors(sparse, None), window, min_parallax, min_votes, lidar_offset, intrinsics, image
    )


def _trusted(
    sparse: torch.Tensor,
    valid: torch.Tensor,
    window: tuple[int, int],
    min_parallax: float,
    min_votes: int,
    lidar_offset: Sequence[float] | torch.Tensor | None,
    intrinsics: torch.Tensor | None,
    image: torch.Tensor | None,
) -> torch.Tensor:
    """The votes of :func:`trusted_anchors` among the anchors ``valid`` of ``sparse``, its arguments checked."""
    rows, cols = window
    if lidar_offset is None:
        return valid
    b, _, h, w = sparse.shape
    with torch.no_grad():
        z = torch.where(valid, sparse.detach(), torch.zeros_like(sparse))
        dtype = torch.promote_types(z.dtype, torch.float32)
        z = z.to(dtype)
        bx, by, bz = _offsets(lidar_offset, b, z)
        fx, fy, cx, cy = _camera(intrinsics, b, h, w, z)
        u = torch.arange(w, device=z.device, dtype=dtype).view(1, 1, 1, w)
        v = torch.arange(h, device=z.device, dtype=dtype).view(1, 1, h, 1)
        # f (b_xy - b_z m_q) per pixel, in pixels x metres: the parallax direction and its scale
        gx = fx * bx - bz * (u - cx)  # = fx (b_x - b_z m_x)
        gy = fy * by - bz * (v - cy)
        scale = torch.sqrt(gx * gx + gy * gy)
        zq = torch.where(valid, z, torch.ones_like(z))
        # scale (z_q - z_n) / ((z_q - b_z) z_n) >= min_parallax  <=>  z_n <= z_max, once per pixel instead of a
        # division per neighbour: z_max = scale z_q / (scale + min_parallax (z_q - b_z)) < z_q (0 where scale is 0),
        # capped below z_q (a nearer neighbour only, whatever the rounding); a missing q collects no votes
        z_max = scale * zq / (scale + min_parallax * (zq - bz).clamp_min(1e-6))
        z_max = torch.minimum(z_max, torch.nextafter(zq, torch.zeros_like(zq)))
        z_max = torch.where(valid, z_max, torch.zeros_like(z_max))
        # missing neighbours (and the padding) are infinitely far: one comparison per shift decides a vote
        ry, rx = rows // 2, cols // 2
        far = torch.where(valid, z, torch.full_like(z, float("inf")))
        padded = torch.nn.functional.pad(far, (rx, rx, ry, ry), value=float("inf"))
        count = torch.uint8 if rows * cols - 1 <= 255 else torch.int32  # votes never wrap around
        votes = torch.zeros_like(z, dtype=count)
        if image is not None:  # the voters' colour sum and the nearest voter's depth, for the image cue
            lab = lab_colours(image, z)
            padded_lab = torch.nn.functional.pad(lab, (rx, rx, ry, ry))
            voted, z_near = torch.zeros_like(lab), torch.full_like(z, float("inf"))
        for dy in range(rows):
            for dx in range(cols):
                if dy == ry and dx == rx:
                    continue
                shifted = padded[..., dy : dy + h, dx : dx + w]
                near = shifted <= z_max
                votes += near
                if image is not None:  # the running minimum is the nearest voter wherever there is a vote
                    voted.addcmul_(near.to(dtype), padded_lab[..., dy : dy + h, dx : dx + w])
                    z_near = torch.minimum(z_near, shifted)
        drop = votes >= min_votes
        if image is not None:
            drop &= ~looks_like_background(lab, voted, votes, z_near, zq, (scale, gx, gy, bz, u, v))
    return valid & ~drop


class TrustedAnchors(nn.Module):
    r"""The occlusion test of :func:`trusted_anchors` as a module that stores its geometry.

    Args:
        window: the neighbourhood: an odd size in pixels or a ``(rows, columns)`` pair of them.
        min_parallax: the smallest see-through band, in pixels, that drops an anchor.
        min_votes: how many nearer anchors must each show such a band.
        lidar_offset: the LiDAR centre in the camera frame in metres (3 numbers), ``None`` for a sensor at the
            camera centre (nothing dropped).
        intrinsics: optional ``(3, 3)`` camera matrix (a buffer); ``forward`` can also take one per call.
        use_image: apply the image cue when ``forward`` is given an ``image`` (``False``: the sparse map alone).

    Shape:
        - sparse: :math:`(B, 1, H, W)`
        - image: :math:`(B, 3, H, W)` or :math:`(B, 1, H, W)`, optional
        - output: :math:`(B, 1, H, W)`, bool

    Examples:
        >>> sparse = torch.zeros(1, 1, 9, 9)
        >>> sparse[..., ::2, ::2] = 10.0
        >>> sparse[..., 4, 5] = 30.0
        >>> K = torch.tensor([[721.5, 0.0, 4.0], [0.0, 721.5, 4.0], [0.0, 0.0, 1.0]])
        >>> TrustedAnchors(intrinsics=K)(sparse).sum().item()
        25

    """

    def __init__(
        self,
        window: int | tuple[int, int] = DEFAULT_WINDOW,
        min_parallax: float = 1.0,
        lidar_offset: Sequence[float] | None = KITTI_LIDAR_OFFSET,
        intrinsics: torch.Tensor | None = None,
        min_votes: int = 2,
        use_image: bool = True,
    ) -> None:
        super().__init__()
        probe = torch.zeros(1, 1, 1, 1)
        trusted_anchors(probe, window=window, min_parallax=min_parallax, min_votes=min_votes, lidar_offset=lidar_offset)
        self.window = _window(window)
        self.min_parallax = float(min_parallax)
        self.min_votes = int(min_votes)
        if not isinstance(use_image, bool):
            raise TypeError(f"use_image must be a bool, got {type(use_image).__name__}.")
        self.use_image = use_image
        self.lidar_offset = None if lidar_offset is None else tuple(float(v) for v in lidar_offset)
        k = None if intrinsics is None else torch.as_tensor(intrinsics).float()
        self.register_buffer("intrinsics", k, persistent=False)  # configuration (saved in the model spec)

    def forward(
        self,
        sparse: torch.Tensor,
        intrinsics: torch.Tensor | None = None,
        lidar_offset: torch.Tensor | None = None,
        image: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The mask of trusted anchors; ``intrinsics`` / ``lidar_offset`` given here override the stored ones.

        ``image`` is used with ``use_image`` (the image cue of :func:`trusted_anchors`), ignored without.
        """
        return trusted_anchors(
            sparse,
            window=self.window,
            min_parallax=self.min_parallax,
            min_votes=self.min_votes,
            lidar_offset=self.lidar_offset if lidar_offset is None else lidar_offset,
            intrinsics=self.intrinsics if intrinsics is None else intrinsics,
            image=image if self.use_image else None,
        )

    def forward_unchecked(
        self, sparse: torch.Tensor, anchors: torch.Tensor, image: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The trusted subset of ``anchors``, the stored geometry, without checking the inputs again.

        For a caller that checked ``sparse`` and ``image`` (on its grid, 1 or 3 channels) and applied the anchor rule:
        ``anchors`` is the ``(B, 1, H, W)`` bool mask of the anchors of ``sparse`` (:class:`~oasis_modules.OASISDC`).
        """
        image = image if self.use_image else None
        return _trusted(
            sparse, anchors, self.window, self.min_parallax, self.min_votes, self.lidar_offset, self.intrinsics, image
        )

    def extra_repr(self) -> str:
        k = None if self.intrinsics is None else "(3, 3)"
        return (
            f"window={self.window}, min_parallax={self.min_parallax:g}, min_votes={self.min_votes}, "
            f"lidar_offset={self.lidar_offset}, intrinsics={k}, use_image={self.use_image}"
        )

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}({self.extra_repr()})"
