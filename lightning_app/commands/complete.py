"""``oasis-dc complete``: complete one frame, training-free (the Poisson prior) or with a fitted checkpoint.

Without monocular weights or a precomputed map, ``--method laplace|nearest|morphological`` completes the frame with a
classical fill (:mod:`oasis_modules.baselines`), training-free; the default, ``--method prior``, needs a map
(``--relative`` or ``--weights``).
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING

from lightning_app.commands._args import (
    CommandParser,
    DefaultsHelpFormatter,
    check_input_file,
    check_output_path,
    torch_device,
)
from lightning_app.commands._model_options import (
    add_anchor_options,
    add_weights_options,
    build_anchor_filter,
    check_weights_options,
    load_weights,
)

if TYPE_CHECKING:  # torch is imported where it is used: ``oasis-dc complete --help`` does not wait for it
    import torch

    from oasis_modules import TrustedAnchors

__all__ = ["METHODS", "complete_frame", "complete_main"]

METHODS = ("prior", "laplace", "nearest", "morphological")
"""The training-free methods of ``complete``: the Poisson prior (which reads a monocular map) and three classical
fills of :mod:`oasis_modules.baselines` (which read none)."""

MIN_FRAME = 3
"""The smallest frame side the package completes (its rule for a depth map: at least 3x3 pixels)."""


def _read_image(path: Path) -> torch.Tensor:
    import numpy as np
    import torch

    from oasis_modules.data._io import read_rgb

    rgb = read_rgb(path)  # (H, W, 3) uint8 RGB, with a clear error for a missing or unreadable file
    return torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).unsqueeze(0).float() / 255.0


def _read_sparse(path: Path, scale: float) -> torch.Tensor:
    import numpy as np
    import torch

    from oasis_modules.data._io import read_depth

    depth = np.ascontiguousarray(read_depth(path, scale), dtype=np.float32)
    return torch.from_numpy(depth)[None, None]


def complete_frame(
    image: torch.Tensor,
    sparse: torch.Tensor,
    relative: torch.Tensor | None,
    *,
    space: str = "disparity",
    d_max: float = 80.0,
    checkpoint: str | None = None,
    device: str | torch.device = "cpu",
    cuda_graph: bool = True,
    anchor_filter=None,
    method: str = "prior",
) -> torch.Tensor:
    """Dense depth ``(1, 1, H, W)`` of one frame: OASIS-DC from ``checkpoint``, or a training-free ``method``.

    With a checkpoint on a CUDA ``device`` and ``cuda_graph=True`` the model runs through
    :class:`~oasis_modules.runner.FrameRunner` (its sync-free forward replayed as one CUDA graph; worth it when
    several frames of one size follow, and equal to the eager result to the solver tolerance); otherwise eagerly.
    The result is on the CPU. ``anchor_filter`` (a :class:`~oasis_modules.TrustedAnchors`) drops the sparse points
    seen through foreground edges; ``None`` keeps the checkpoint's setting (none for the training-free methods), and
    ``False`` turns a checkpoint's filter off.

    Args:
        image: ``(1, 3, H, W)`` RGB in ``[0, 1]``.
        sparse: ``(1, 1, H, W)`` metres, 0 = missing.
        relative: ``(1, 1, H, W)`` monocular map in ``space``; ``None`` for a classical ``method``.
        space: ``"disparity"`` or ``"depth"``.
        d_max: largest depth in metres; the training-free results are clamped to ``[0, d_max]``.
        checkpoint: a fitted OASIS-DC checkpoint; ``None`` for the training-free ``method``.
        device: where to run.
        cuda_graph: with a checkpoint on CUDA, replay the model as one CUDA graph.
        anchor_filter: see above.
        method: without a checkpoint, one of :data:`METHODS`: ``"prior"`` (the Poisson prior, which needs
            ``relative``), or the map-free fills ``"laplace"``, ``"nearest"`` and ``"morphological"``
            (:func:`~oasis_modules.baselines.laplace_fill`, :func:`~oasis_modules.baselines.nearest_fill`,
            :func:`~oasis_modules.baselines.morphological_fill`; they ignore ``image`` and ``relative``).

    Raises:
        ValueError: for an unknown ``method``, a classical ``method`` with a ``checkpoint``, no ``relative`` where it
            is needed, a checkpoint whose prior aligns in another ``space``, or a frame the method refuses.

    """
    import torch

    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}.")
    if method != "prior" and checkpoint is not None:
        raise ValueError(f"method {method!r} is a classical fill; a checkpoint runs OASIS-DC (method 'prior').")
    if relative is None and method == "prior":
        raise ValueError("the Poisson prior and OASIS-DC need a relative map; the classical fills do not.")
    device = torch.device(device)
    image, sparse = image.to(device), sparse.to(device)
    if method != "prior":
        from oasis_modules.baselines import laplace_fill, morphological_fill, nearest_fill

        with torch.no_grad():
            if anchor_filter:
                sparse = torch.where(anchor_filter(sparse, image=image), sparse, torch.zeros_like(sparse))
            if method == "laplace":
                out = laplace_fill(sparse)
            elif method == "nearest":
                out = nearest_fill(sparse)
            else:
                out = morphological_fill(sparse, d_max=max(100.0, d_max))
            return out.clamp(0, d_max).cpu()
    relative = relative.to(device)
    if checkpoint is None:
        from oasis_modules import PoissonPrior

        with torch.no_grad():
            prior = PoissonPrior(space=space, d_max=d_max, anchor_filter=anchor_filter or None)
            return prior(relative, sparse, image=image).clamp(0, d_max).cpu()
    from lightning_app.checkpoint_io import load_checkpoint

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


def _parser() -> CommandParser:
    """The parser of ``oasis-dc complete``, with every option and its help."""
    p = CommandParser(
        prog="oasis-dc complete",
        description=__doc__.splitlines()[0].replace("``", ""),
        formatter_class=DefaultsHelpFormatter,
    )
    p.add_argument("--image", required=True, type=Path, help="RGB image")
    p.add_argument("--sparse", required=True, type=Path, help="sparse depth: 16-bit PNG (see --depth-scale) or .npy")
    p.add_argument(
        "--method",
        choices=METHODS,
        default="prior",
        help="without --checkpoint: the Poisson prior (default; needs --relative or --weights), or a classical fill "
        "that needs no monocular map: laplace (harmonic), nearest (neighbour), morphological (IP-Basic style)",
    )
    src = p.add_mutually_exclusive_group()  # required for --method prior, checked after parsing
    src.add_argument("--relative", type=Path, help="a precomputed monocular map (.npy, .pfm, 16-bit .png)")
    src.add_argument("--weights", type=Path, help="a local Depth Anything V2 checkpoint to compute the map with")
    p.add_argument("--space", choices=("disparity", "depth"), default=None, help="the map's space (default: its own)")
    p.add_argument("--checkpoint", default=None, help="a fitted OASIS-DC checkpoint (omit: training-free --method)")
    p.add_argument(
        "--depth-scale", type=float, default=256.0, help="PNG value per metre of --sparse (KITTI 256, NYU 1000)"
    )
    p.add_argument(
        "--png-scale",
        type=float,
        default=None,
        help="for a 16-bit PNG --relative map, and then required: the PNG value per unit of the map, as "
        "precompute-mde --png-scale wrote it (default: none)",
    )
    p.add_argument("--d-max", type=float, default=80.0, help="largest depth in metres")
    out_help = "output 16-bit PNG (KITTI scale), plus <out>_preview.png"
    p.add_argument("--out", required=True, type=_png_path, help=out_help)
    p.add_argument("--overwrite", action="store_true", help="replace an existing output")
    p.add_argument("--device", default=None, help="torch device (default: cuda when available, else cpu)")
    p.add_argument(
        "--cuda-graph",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="on a GPU, run the checkpoint's model as one CUDA-graph replay (sync-free path); --no-cuda-graph: eager",
    )
    add_weights_options(p)
    add_anchor_options(p)
    return p


def _check_method(p: CommandParser, args: argparse.Namespace) -> None:
    """Refuse a method without the map it reads (the prior, a checkpoint), or a classical fill with one."""
    has_map = args.relative is not None or args.weights is not None
    if args.method == "prior" and not has_map:
        what = "OASIS-DC (--checkpoint)" if args.checkpoint else "--method prior (the default)"
        p.error(
            f"{what} needs a monocular map: pass --relative FILE or --weights FILE, or use a map-free fill "
            "(--method laplace, nearest or morphological)"
        )
    if args.method != "prior":
        if args.checkpoint is not None:
            p.error(f"--checkpoint runs OASIS-DC, which reads a monocular map; drop --method {args.method}")
        if has_map:
            given = "--relative" if args.relative is not None else "--weights"
            p.error(f"--method {args.method} reads no monocular map: drop {given} (or use --method prior)")


def _check_scales(p: CommandParser, args: argparse.Namespace) -> None:
    """Refuse a scale or a range that is not a positive number."""
    scales = (("--depth-scale", args.depth_scale), ("--d-max", args.d_max), ("--png-scale", args.png_scale))
    for option, value in scales:
        if value is not None and not (math.isfinite(value) and value > 0):
            p.error(f"{option} must be a positive number, got {value}")


def _png_path(text: str) -> Path:
    """``--out``: a file name ending in ``.png`` (the bytes written are a PNG), not a folder (``out/``).

    Raises:
        argparse.ArgumentTypeError: otherwise; argparse prints it in one line naming ``--out``, exit status 2.

    """
    if text.endswith(("/", os.sep)):
        raise argparse.ArgumentTypeError(f"{text!r} names a folder; expected a file name ending in .png (out/d.png)")
    if Path(text).suffix.lower() != ".png" and not Path(text).is_dir():  # a folder: check_output_path names it
        suffix = Path(text).suffix or "no suffix"
        raise argparse.ArgumentTypeError(f"expected a file name ending in .png (a 16-bit PNG is written), got {suffix}")
    return Path(text)


def _check_paths(p: CommandParser, args: argparse.Namespace) -> Path:
    """Check the input files and the outputs before anything is read; return the preview's path.

    A missing input, or an input or output that is a folder, raises the error of :func:`check_input_file` or
    :func:`check_output_path`, which ``oasis-dc`` prints in one line; an output that exists without ``--overwrite``
    is a usage error.
    """
    check_input_file("--image", args.image, "an RGB image file")
    check_input_file("--sparse", args.sparse, "a sparse-depth file (16-bit PNG or .npy)")
    check_input_file("--relative", args.relative, "a monocular map file (.npy, .pfm, 16-bit .png)")
    if args.relative is not None and args.relative.suffix.lower() == ".png" and args.png_scale is None:
        p.error(f"--relative {args.relative} is a 16-bit PNG map: pass --png-scale (the PNG value per unit of the map)")
    check_input_file("--weights", args.weights, "a Depth Anything V2 checkpoint file")
    check_input_file("--checkpoint", None if args.checkpoint is None else Path(args.checkpoint), "a checkpoint file")
    check_output_path("--out", args.out, "the output PNG's file name")
    preview = args.out.with_name(args.out.stem + "_preview.png")
    if args.out.exists() and not args.overwrite:
        p.error(f"--out {args.out} exists; pass --overwrite to replace it")
    if preview.is_dir():
        p.error(f"--out: its preview {str(preview)!r} is a folder; choose another --out")
    if preview.exists() and not args.overwrite:
        p.error(f"--out: its preview {preview} exists; pass --overwrite to replace it")
    return preview


def _device(p: CommandParser, args: argparse.Namespace) -> torch.device:
    """The torch device of ``--device`` (default: CUDA when this torch sees a GPU, else the CPU)."""
    import torch

    try:
        return torch_device("--device", args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    except ValueError as err:
        p.error(str(err).rstrip("."))


def _read_frame(p: CommandParser, args: argparse.Namespace) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``(1, 3, H, W)`` image and the ``(1, 1, H, W)`` sparse map, refused if too small or of other sizes."""
    image = _read_image(args.image)
    sparse = _read_sparse(args.sparse, args.depth_scale)
    for option, frame in (("--image", image), ("--sparse", sparse)):
        if min(frame.shape[-2:]) < MIN_FRAME:
            height, width = frame.shape[-2:]
            p.error(f"{option}: the frame is {height}x{width} (H x W); at least {MIN_FRAME}x{MIN_FRAME} is needed")
    if image.shape[-2:] != sparse.shape[-2:]:
        p.error(f"the image is {tuple(image.shape[-2:])} but the sparse map is {tuple(sparse.shape[-2:])} (H, W)")
    return image, sparse


def _monocular_map(p: CommandParser, args: argparse.Namespace, image: torch.Tensor) -> tuple[torch.Tensor | None, str]:
    """The ``(1, 1, H, W)`` monocular map of ``--relative`` or of the ``--weights`` model, and its space.

    ``None`` for a classical fill, which reads none; the space is then ``--space`` (default disparity), unused.
    """
    import numpy as np
    import torch

    relative, space = None, args.space or "disparity"
    if args.relative is not None:
        from oasis_modules.mde import read_map

        relative = read_map(args.relative, png_scale=args.png_scale)
        relative = torch.from_numpy(np.ascontiguousarray(relative)).float()[None, None]
    elif args.weights is not None:
        model = load_weights(args)
        with torch.no_grad():
            pred = model.infer(image)
        relative, space = pred.value, pred.space
        if args.space is not None and args.space != space:
            p.error(f"--space {args.space} contradicts the model's output, which is {space}")
    if relative is not None and relative.shape[-2:] != image.shape[-2:]:
        p.error(f"the relative map is {tuple(relative.shape[-2:])} but the image is {tuple(image.shape[-2:])} (H, W)")
    return relative, space


def _filter_once(
    sparse: torch.Tensor, image: torch.Tensor, anchor_filter: TrustedAnchors | bool | None
) -> tuple[torch.Tensor, TrustedAnchors | bool | None, str]:
    """``sparse`` with the filter's drops removed, the filter the method then runs with, and the points' count.

    The filter runs here, once, so that the count can name what it drops; the method then runs on the filtered map
    with its own filter off (``False``). Without a filter (``None`` or ``False``) everything passes unchanged.
    """
    import torch

    points = f"{int((sparse > 0).sum())} sparse points"
    if anchor_filter:
        keep = anchor_filter(sparse, image=image)
        points += f", {int(((sparse > 0) & ~keep).sum())} dropped as seen through foreground edges"
        sparse, anchor_filter = torch.where(keep, sparse, torch.zeros_like(sparse)), False
    return sparse, anchor_filter, points


def _write_outputs(p: CommandParser, args: argparse.Namespace, preview: Path, depth: torch.Tensor) -> None:
    """Write the 16-bit depth PNG of ``--out`` and its colour preview; a failed write names ``--out``."""
    from lightning_app.figures import colorize_depth
    from lightning_app.writer import write_depth_png, write_png_atomic

    try:
        write_depth_png(args.out, depth[0, 0], overwrite=args.overwrite)
    except FileExistsError:  # checked before the work: another run wrote it meanwhile
        p.error(f"--out: {str(args.out)!r} appeared while this run worked (another run writing it?); it is not "
                "replaced: pass --overwrite to replace it")  # fmt: skip
    except OSError as err:  # the system names the hidden temporary file: name the option and the target instead
        p.error(f"--out: cannot write {str(args.out)!r} ({err.strerror or err})")
    try:
        write_png_atomic(preview, colorize_depth(depth[0, 0], args.d_max), overwrite=args.overwrite)
    except OSError as err:  # no map without its preview: a rerun must not find a result it would refuse to replace
        Path(args.out).unlink(missing_ok=True)
        reason = "it appeared while this run worked" if isinstance(err, FileExistsError) else err.strerror or err
        p.error(f"--out: cannot write the preview {str(preview)!r} ({reason}); the depth map was removed")


def _mode(args: argparse.Namespace) -> str:
    """How the frame was completed, for the closing line."""
    fills = {"laplace": "Laplace", "nearest": "nearest-neighbour", "morphological": "morphological"}
    if args.method != "prior":
        return f"training-free {fills[args.method]} fill, no monocular map"
    return "OASIS-DC checkpoint" if args.checkpoint else "training-free Poisson prior"


def complete_main(argv: list[str]) -> int:
    """``oasis-dc complete``: complete one frame and write its depth map and a preview.

    Args:
        argv: the command's arguments, after ``complete``.

    Returns:
        0 once both files are written; a user error exits with status 2 (:class:`CommandParser`).

    """
    p = _parser()
    args = p.parse_args(argv)
    check_weights_options(p, args)
    _check_method(p, args)
    _check_scales(p, args)
    preview = _check_paths(p, args)
    anchor_filter = build_anchor_filter(p, args)
    device = _device(p, args)
    image, sparse = _read_frame(p, args)
    relative, space = _monocular_map(p, args, image)
    sparse, anchor_filter, points = _filter_once(sparse, image, anchor_filter)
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
        method=args.method,
    )
    _write_outputs(p, args, preview, depth)
    print(f"wrote {args.out} and {preview} ({_mode(args)}, {points})")
    return 0
