"""Options of the model that several commands share: the anchor filter and the Depth Anything ``--weights`` model.

``complete`` and ``evaluate`` both take ``--anchor-filter`` / ``--lidar-offset`` (which sparse points to trust) and
``--kind`` / ``--max-depth`` (what their ``--weights`` model predicts); they add, check and build them here, so that
the two commands take them with the same help, the same defaults and the same messages. Nothing here imports torch at
import time: ``--help`` stays fast.
"""

from __future__ import annotations

import argparse
import math
from typing import TYPE_CHECKING

from lightning_app.commands._args import MDE_KINDS

if TYPE_CHECKING:
    from oasis_modules import TrustedAnchors
    from oasis_modules.mde import DepthAnythingV2

__all__ = [
    "add_anchor_options",
    "add_weights_options",
    "build_anchor_filter",
    "check_weights_options",
    "load_weights",
]


def add_anchor_options(p: argparse.ArgumentParser) -> None:
    """Add ``--anchor-filter`` and ``--lidar-offset`` to ``p``.

    Args:
        p: the command's parser.

    """
    p.add_argument(
        "--anchor-filter",
        choices=("on", "geometry", "off"),
        default=None,
        help="drop sparse points seen through foreground edges (oasis_modules.trusted_anchors; docs/anchors.md): "
        "on: the sparse map, the LiDAR geometry and the image cue; geometry: without the image; "
        "default: a checkpoint's own setting, off for the training-free methods",
    )
    p.add_argument(
        "--lidar-offset",
        type=float,
        nargs=3,
        metavar=("X", "Y", "Z"),
        default=None,
        help="the LiDAR centre in the camera frame, metres (x right, y down, z forward); default KITTI's "
        "0.06 -0.08 -0.27",
    )


def build_anchor_filter(p: argparse.ArgumentParser, args: argparse.Namespace) -> TrustedAnchors | bool | None:
    """The :class:`~oasis_modules.TrustedAnchors` that ``--anchor-filter`` and ``--lidar-offset`` ask for.

    Args:
        p: the command's parser, which reports a bad combination (one line, exit status 2).
        args: the parsed options.

    Returns:
        ``None`` where ``--anchor-filter`` is not given (a checkpoint keeps its own setting), ``False`` for ``off``,
        else the filter, with the image cue for ``on`` and without it for ``geometry``.

    """
    from oasis_modules.anchors import KITTI_LIDAR_OFFSET, TrustedAnchors

    if args.lidar_offset is not None:
        if args.anchor_filter not in ("on", "geometry"):
            p.error("--lidar-offset needs --anchor-filter on (or geometry)")
        if not all(math.isfinite(v) for v in args.lidar_offset):
            p.error(f"--lidar-offset must be 3 finite numbers (metres), got {args.lidar_offset}")
    if args.anchor_filter is None:
        return None
    if args.anchor_filter == "off":
        return False
    offset = tuple(args.lidar_offset or KITTI_LIDAR_OFFSET)
    return TrustedAnchors(lidar_offset=offset, use_image=args.anchor_filter == "on")


def add_weights_options(p: argparse.ArgumentParser) -> None:
    """Add ``--kind`` and ``--max-depth``, which describe the command's ``--weights`` model, to ``p``.

    Args:
        p: the command's parser; the command adds ``--weights`` itself (where it sits in its group of map sources).

    """
    p.add_argument(
        "--kind",
        choices=MDE_KINDS,
        default="relative",
        help="with --weights: what the model predicts, relative (disparity up to scale and shift, the official "
        "depth_anything_v2_vit*.pth) or metric (metres, the ..._metric_hypersim_/_metric_vkitti_ files)",
    )
    p.add_argument(
        "--max-depth",
        type=float,
        default=None,
        help="with --weights and --kind metric: the model's range in metres, 20 indoor, 80 outdoor (default: the "
        "file's metadata or config; an official file name's range is used with a warning that it is a guess)",
    )


def check_weights_options(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse ``--kind metric`` or ``--max-depth`` without ``--weights``, and a range for a relative model.

    Args:
        p: the command's parser, which reports the error (one line, exit status 2).
        args: the parsed options, with ``weights``, ``kind`` and ``max_depth``.

    """
    if args.weights is None and (args.kind != "relative" or args.max_depth is not None):
        given = "--max-depth" if args.max_depth is not None else f"--kind {args.kind}"
        p.error(f"{given} describes the --weights model; pass --weights FILE (or drop {given})")
    if args.max_depth is not None:
        if args.kind != "metric":
            p.error(f"--max-depth applies to --kind metric only, got --kind {args.kind}")
        if not (math.isfinite(args.max_depth) and args.max_depth > 0):
            p.error(f"--max-depth must be a positive number (metres), got {args.max_depth}")


def load_weights(args: argparse.Namespace) -> DepthAnythingV2:
    """The frozen Depth Anything V2 model of ``--weights``, of ``--kind``, with ``--max-depth``.

    Args:
        args: the parsed options, checked by :func:`check_weights_options`.

    Returns:
        The model, on the CPU.

    Raises:
        oasis_modules.mde.CheckpointError: for a file that is not a Depth Anything V2 checkpoint of that kind.

    """
    from oasis_modules.mde import load_depth_anything_v2

    return load_depth_anything_v2(args.weights, kind=args.kind, max_depth=args.max_depth)
