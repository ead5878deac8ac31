"""``oasis-dc complete``: complete one frame, training-free (the Poisson prior) or with a fitted checkpoint."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import torch

from lightning_app.writer import colorize_depth, write_depth_png, write_png_atomic

__all__ = ["complete_frame", "complete_main"]


def _read_image(path: Path) -> torch.Tensor:
    from oasis_modules.data._io import read_rgb

    rgb = read_rgb(path)  # (H, W, 3) uint8 RGB, with a clear error for a missing or unreadable file
    return torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).unsqueeze(0).float() / 255.0


def _read_sparse(path: Path, scale: float) -> torch.Tensor:
    from oasis_modules.data._io import read_depth

    depth = np.ascontiguousarray(read_depth(path, scale), dtype=np.float32)
    return torch.from_numpy(depth)[None, None]


def _anchor_options(p: argparse.ArgumentParser) -> None:
    """``--anchor-filter`` and ``--lidar-offset``, shared by ``complete`` and ``evaluate``."""
    p.add_argument(
        "--anchor-filter",
        choices=("on", "off"),
        default=None,
        help="drop sparse points seen through foreground edges (oasis_modules.trusted_anchors; docs/anchors.md); "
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


def _anchor_filter(p: argparse.ArgumentParser, args: argparse.Namespace):
    """The :class:`~oasis_modules.TrustedAnchors` the options ask for: ``None`` (unset), ``False`` (off) or one."""
    import math

    from oasis_modules.anchors import KITTI_LIDAR_OFFSET, TrustedAnchors

    if args.lidar_offset is not None:
        if args.anchor_filter != "on":
            p.error("--lidar-offset needs --anchor-filter on")
        if not all(math.isfinite(v) for v in args.lidar_offset):
            p.error(f"--lidar-offset must be 3 finite numbers (metres), got {args.lidar_offset}")
    if args.anchor_filter is None:
        return None
    if args.anchor_filter == "off":
        return False
    return TrustedAnchors(lidar_offset=tuple(args.lidar_offset or KITTI_LIDAR_OFFSET))


def complete_frame(
    image: torch.Tensor,
    sparse: torch.Tensor,
    relative: torch.Tensor,
    *,
    space: str = "disparity",
    d_max: float = 80.0,
    checkpoint: str | None = None,
    device: str | torch.device = "cpu",
    cuda_graph: bool = True,
    anchor_filter=None,
) -> torch.Tensor:
    """Dense depth ``(1, 1, H, W)`` of one frame: OASIS-DC from ``checkpoint``, or the Poisson prior without one.

    With a checkpoint on a CUDA ``device`` and ``cuda_graph=True`` the model runs through
    :class:`~oasis_modules.runner.FrameRunner` (its sync-free forward replayed as one CUDA graph; worth it when
    several frames of one size follow, and equal to the eager result to the solver tolerance); otherwise eagerly.
    The result is on the CPU. ``anchor_filter`` (a :class:`~oasis_modules.TrustedAnchors`) drops the sparse points
    seen through foreground edges; ``None`` keeps the checkpoint's setting (none for the training-free prior), and
    ``False`` turns a checkpoint's filter off.
    """
    device = torch.device(device)
    image, sparse, relative = (t.to(device) for t in (image, sparse, relative))
    if checkpoint is None:
        from oasis_modules import PoissonPrior

        with torch.no_grad():
            prior = PoissonPrior(space=space, d_max=d_max, anchor_filter=anchor_filter or None)
            return prior(relative, sparse).clamp(0, d_max).cpu()
    from lightning_app.module import load_checkpoint

    model = load_checkpoint(checkpoint).model
    if model.prior.space != space:
        raise ValueError(
            f"the checkpoint's prior aligns in space={model.prior.space!r}, but the relative map is {space!r}."
        )
    if anchor_filter is not None:
        model.anchor_filter = anchor_filter or None
    model = model.to(device)
    if device.type == "cuda" and cuda_graph:
        from oasis_modules.runner import FrameRunner

        return FrameRunner(model, "cuda-graph")(image, sparse, relative).depth.cpu()
    with torch.no_grad():
        return model(image, sparse, relative).depth.cpu()


def complete_main(argv: list[str]) -> int:
    """Parse the options of ``oasis-dc complete`` and write the completed depth map."""
    p = argparse.ArgumentParser(prog="oasis-dc complete", description=__doc__.splitlines()[0])
    p.add_argument("--image", required=True, type=Path, help="RGB image")
    p.add_argument("--sparse", required=True, type=Path, help="sparse depth: 16-bit PNG (see --depth-scale) or .npy")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--relative", type=Path, help="a precomputed monocular map (.npy, .pfm, 16-bit .png)")
    src.add_argument("--weights", type=Path, help="a local Depth Anything V2 checkpoint to compute the map with")
    p.add_argument("--space", choices=("disparity", "depth"), default=None, help="the map's space (default: its own)")
    p.add_argument("--checkpoint", default=None, help="a fitted OASIS-DC checkpoint (omit: training-free prior)")
    p.add_argument("--depth-scale", type=float, default=256.0, help="PNG value per metre (KITTI 256, NYU 1000)")
    p.add_argument(
        "--png-scale",
        type=float,
        default=None,
        help="for a 16-bit PNG --relative map: the PNG value per unit of the map (its maps_io png_scale)",
    )
    p.add_argument("--d-max", type=float, default=80.0, help="largest depth in metres")
    p.add_argument("--out", required=True, type=Path, help="output 16-bit PNG (KITTI scale), plus <out>_preview.png")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output")
    p.add_argument("--device", default=None, help="torch device (default: cuda when available, else cpu)")
    p.add_argument(
        "--cuda-graph",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="on a GPU, run the checkpoint's model as one CUDA-graph replay (sync-free path); --no-cuda-graph: eager",
    )
    _anchor_options(p)
    args = p.parse_args(argv)
    scales = (("--depth-scale", args.depth_scale), ("--d-max", args.d_max), ("--png-scale", args.png_scale))
    for option, value in scales:
        if value is not None and not (math.isfinite(value) and value > 0):
            p.error(f"{option} must be a positive number, got {value}")
    anchor_filter = _anchor_filter(p, args)
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(device)
    except RuntimeError:
        p.error(f"--device {args.device!r} is not a torch device (cpu, cuda, cuda:1, ...)")
    if device.type == "cuda" and not torch.cuda.is_available():
        p.error(f"--device {args.device} asks for CUDA, but this torch sees no GPU")
    if args.out.exists() and not args.overwrite:
        p.error(f"{args.out} exists; pass --overwrite to replace it")
    image = _read_image(args.image)
    sparse = _read_sparse(args.sparse, args.depth_scale)
    if image.shape[-2:] != sparse.shape[-2:]:
        p.error(f"the image is {tuple(image.shape[-2:])} but the sparse map is {tuple(sparse.shape[-2:])} (H, W)")
    if args.relative is not None:
        from oasis_modules.mde import read_map

        relative = read_map(args.relative, png_scale=args.png_scale)
        relative = torch.from_numpy(np.ascontiguousarray(relative)).float()[None, None]
        space = args.space or "disparity"
    else:
        from oasis_modules.mde import load_depth_anything_v2

        model = load_depth_anything_v2(args.weights)
        with torch.no_grad():
            pred = model.infer(image)
        relative, space = pred.value, pred.space
        if args.space is not None and args.space != space:
            p.error(f"--space {args.space} contradicts the model's output, which is {space}")
    if relative.shape[-2:] != image.shape[-2:]:
        p.error(f"the relative map is {tuple(relative.shape[-2:])} but the image is {tuple(image.shape[-2:])} (H, W)")
    depth = complete_frame(
        image,
        sparse,
        relative,
        space=space,
        d_max=args.d_max,
        checkpoint=args.checkpoint,
        device=device,
        cuda_graph=args.cuda_graph,
        anchor_filter=anchor_filter,
    )
    write_depth_png(args.out, depth[0, 0])
    preview = args.out.with_name(args.out.stem + "_preview.png")
    write_png_atomic(preview, colorize_depth(depth[0, 0], args.d_max))
    mode = "OASIS-DC checkpoint" if args.checkpoint else "training-free Poisson prior"
    points = f"{int((sparse > 0).sum())} sparse points"
    if anchor_filter:
        dropped = int(((sparse > 0) & ~anchor_filter(sparse)).sum())
        points += f", {dropped} dropped as seen through foreground edges"
    print(f"wrote {args.out} and {preview} ({mode}, {points})")
    return 0
