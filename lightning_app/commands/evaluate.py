"""``oasis-dc evaluate``: every completion method on a dataset, one table of errors and run times.

The methods: nearest-neighbour fill, Laplace (harmonic) interpolation, a morphological fill in the style of IP-Basic
(none of these look at the image or the monocular map), the monocular map after scale-and-shift alignment to the
sparse points, the Poisson prior, and any fitted OASIS-DC models. Errors are the KITTI devkit's (per image over its
valid ground truth, then averaged over images), in metres here; run times are per frame, medians, on the CPU unless
the models were moved elsewhere.

Without a relative map (no ``relative/`` folder, no ``--relative``, ``--weights`` or ``--surrogate``) only the three
classical fills are scored, training-free and without monocular weights; the table header says so. Any folder layout
is read (``--rgb-dir``, ``--sparse-dir``, ``--gt-dir``), files named differently in each sub-folder are paired by a
name pattern (``--rgb-glob 'rgb_*' --gt-glob 'sync_depth_*'``: the ``*`` is the frame's name), optionally cropped as
KITTI (``--kitti-crop``); the NYUv2 protocol draws the sparse input from the ground truth (``--sample-points 500
--seed 0``), so that no sparse folder is needed; ``--frames N`` adds a table of the first N frames' errors.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from lightning_app.commands._args import CommandParser, DefaultsHelpFormatter, check_output_path
from lightning_app.commands._model_options import (
    add_anchor_options,
    add_weights_options,
    build_anchor_filter,
    check_weights_options,
    load_weights,
)
from lightning_app.evaluation import (
    CLASSICAL_METHODS,
    Method,
    evaluate_dataset,
    method_table,
    report_text,
    write_results,
)

__all__ = ["evaluate_main"]

if TYPE_CHECKING:  # torch and the rest of the package are imported where they are used: ``--help`` does not wait
    from oasis_modules import TrustedAnchors
    from oasis_modules.data import DepthFolder

ORACLE_LABEL = "oracle structure: surrogate map made from the ground truth, an upper bound, not a result"
"""How ``--surrogate-source gt`` labels the table header and every row that uses the map."""


def _surrogate(dataset, strength: float, source: str = "sparse"):
    """``dataset`` with ``relative`` replaced by :func:`~oasis_modules.synthetic.surrogate_relative_map`.

    Frame ``i`` is seeded with ``i``; with ``source="sparse"`` (the default) the ground truth is not even passed on.
    """
    from oasis_modules.synthetic import surrogate_relative_map

    def with_surrogate(item: dict, i: int) -> dict:
        gt = item["gt"][None] if source == "gt" else None
        item["relative"] = surrogate_relative_map(item["sparse"][None], strength, i, source=source, gt=gt)[0]
        return item

    return _mapped(dataset, with_surrogate)


def _mapped(dataset, change: Callable[[dict, int], dict]):
    """``dataset`` whose frame ``i`` is ``change(a copy of dataset[i], i)``, with the same ``keys`` and length."""
    import torch

    class _Mapped(torch.utils.data.Dataset):
        keys = getattr(dataset, "keys", None)

        def __len__(self):
            return len(dataset)

        def __getitem__(self, i):
            return change(dict(dataset[i]), i)

    return _Mapped()


def _label_oracle(methods: dict[str, Method]) -> dict[str, Method]:
    """The methods that read the map, renamed so that an oracle-structure row cannot pass for a result."""
    return {(n if n in CLASSICAL_METHODS else f"{n} [oracle structure]"): fn for n, fn in methods.items()}


def _frame_seed(seed: int, key: str) -> int:
    """The seed of the points drawn for the frame ``key``: a function of ``seed`` and the key only."""
    import numpy as np

    return int(np.random.SeedSequence([seed, zlib.crc32(key.encode())]).generate_state(1)[0])


def _sampled(dataset, points: int, seed: int):
    """``dataset`` with ``sparse`` replaced by ``points`` valid ground-truth pixels drawn at random (NYUv2 protocol).

    The draw is :func:`~oasis_modules.synthetic.uniform_samples` on the frame's (cropped) ground truth, seeded by
    ``seed`` and the frame's key (so a frame keeps its points when others are added or ``--limit`` changes). A frame
    with ``points`` or fewer valid pixels is refused with a ``ValueError`` naming it and the counts: drawing every
    pixel would feed the ground truth itself to the methods and score them near 0.
    """
    import torch

    from oasis_modules.synthetic import uniform_samples

    def with_samples(item: dict, i: int) -> dict:
        key = str(item.get("key", i))
        gt = item["gt"][None]
        valid = int(((gt > 0) & torch.isfinite(gt)).sum())
        if points >= valid:
            raise ValueError(
                f"frame {key!r}: --sample-points {points} must be fewer than its {valid} valid ground-truth "
                "pixels (after the crop): drawing them all would score the ground truth against itself."
            )
        item["sparse"] = uniform_samples(gt, points, _frame_seed(seed, key))[0]
        return item

    return _mapped(dataset, with_samples)


_GLOB_HELP = (
    "a file-name pattern with one * that stands for the frame's name, pairing files named differently in each "
    "sub-folder (e.g. --rgb-glob 'rgb_*' --gt-glob 'sync_depth_*' pairs rgb_00050.jpg with sync_depth_00050.png); "
    "without a suffix any suffix is taken; default: the frame's name itself"
)


def _parser() -> CommandParser:
    """The parser of ``oasis-dc evaluate``, with every option and its help (in the order ``--help`` lists them)."""
    p = CommandParser(
        prog="oasis-dc evaluate",
        description=__doc__.splitlines()[0].replace("``", ""),
        formatter_class=DefaultsHelpFormatter,
    )
    _add_folder_options(p)
    _add_map_options(p)
    _add_run_options(p)
    add_weights_options(p)
    add_anchor_options(p)
    return p


def _add_folder_options(p: CommandParser) -> None:
    """The dataset's folders, its file-name patterns, the crop, the sparse input drawn from the ground truth."""
    p.add_argument(
        "--data", required=True, type=Path, help="a DepthFolder: rgb/, sparse/, gt/, optional relative/ (see --*-dir)"
    )
    p.add_argument("--rgb-dir", default="rgb", help="the RGB sub-folder of --data (default rgb; KITTI: image)")
    p.add_argument(
        "--sparse-dir",
        default=None,
        help="the sparse-depth sub-folder of --data (default sparse; KITTI: velodyne_raw); its files are the frames",
    )
    p.add_argument(
        "--gt-dir", default="gt", help="the ground-truth sub-folder of --data (default gt; KITTI: groundtruth)"
    )
    p.add_argument("--rgb-glob", metavar="PATTERN", default=None, help=f"the RGB files: {_GLOB_HELP}")
    p.add_argument("--sparse-glob", metavar="PATTERN", default=None, help="the same for the sparse files")
    p.add_argument(
        "--gt-glob",
        metavar="PATTERN",
        default=None,
        help="the same for the ground-truth files (with --sample-points they are the frames)",
    )
    p.add_argument(
        "--kitti-crop",
        action="store_true",
        help="crop every frame to KITTI's bottom-centre 1216x352 (the size of its validation and test sets)",
    )
    p.add_argument(
        "--sample-points",
        type=int,
        default=None,
        metavar="N",
        help="the NYUv2 protocol: N valid ground-truth pixels drawn at random (after the crop) as the sparse input, "
        "instead of a sparse folder; the frames are then the files of --gt-dir; N must be fewer than a frame's "
        "valid pixels",
    )
    p.add_argument(
        "--seed", type=int, default=None, help="with --sample-points: the seed of the draw (default 0; per frame key)"
    )
    p.add_argument("--depth-scale", type=float, default=256.0, help="PNG value per metre of sparse/ (and gt/)")
    p.add_argument(
        "--gt-depth-scale", type=float, default=None, help="the same for gt/ if it differs (default: --depth-scale)"
    )


def _add_map_options(p: CommandParser) -> None:
    """Where the relative maps come from (a folder, a model, a surrogate), their space, and the fitted models."""
    src = p.add_mutually_exclusive_group()
    src.add_argument(
        "--relative",
        type=Path,
        help="a folder of precomputed relative maps (default: data/relative; without any map only the classical "
        "fills are scored)",
    )
    src.add_argument("--weights", type=Path, help="a local Depth Anything V2 checkpoint to compute the maps with")
    src.add_argument(
        "--surrogate",
        type=float,
        metavar="STRENGTH",
        help="simulate the maps with oasis_modules.synthetic.surrogate_relative_map (a simulation, no network; "
        "1.0 = AbsRel 0.08); made from the sparse input unless --surrogate-source gt",
    )
    p.add_argument(
        "--surrogate-source",
        choices=("sparse", "gt"),
        default="sparse",
        help="what the surrogate is made from: the sparse input (default, leak-free) or the ground truth (an oracle: "
        "the scene's true structure, an upper bound; its rows are labelled [oracle structure])",
    )
    p.add_argument(
        "--space",
        choices=("disparity", "depth"),
        default=None,
        help="the maps' space (default: the --weights model's output, else disparity)",
    )
    p.add_argument(
        "--checkpoint", action="append", default=[], help="a fitted OASIS-DC checkpoint (repeatable; needs maps)"
    )


def _add_run_options(p: CommandParser) -> None:
    """The depth range, how many frames, what a bad frame does, and where the tables go."""
    p.add_argument("--d-max", type=float, default=80.0, help="largest depth in metres")
    p.add_argument("--limit", type=int, default=None, metavar="N", help="at most N frames (default: all)")
    p.add_argument(
        "--frames",
        type=int,
        default=None,
        metavar="N",
        help="add a per-frame table (RMSE of every method) of the first N scored frames; all of them go to "
        "per_frame.json (default: none)",
    )
    p.add_argument(
        "--on-error",
        choices=("stop", "skip"),
        default="stop",
        help="a frame that cannot be scored (too few points, a bad or unreadable map: a NaN, a truncated file): "
        "stop naming it and its file (default), or skip it for every method and list it",
    )
    p.add_argument("--out", type=Path, default=Path("outputs/evaluate"), help="where table.md and results.json go")


def _check_values(p: CommandParser, args: argparse.Namespace) -> None:
    """Refuse counts, seeds, scales, surrogate strengths and name patterns out of range, and an unwritable ``--out``."""
    from oasis_modules.data.folder import check_name_pattern

    check_weights_options(p, args)
    for option, value in (("--frames", args.frames), ("--limit", args.limit), ("--sample-points", args.sample_points)):
        if value is not None and value < 1:
            p.error(f"{option} must be at least 1, got {value}")
    if args.seed is not None and args.seed < 0:
        p.error(f"--seed must be 0 or more, got {args.seed}")
    scales = (("--depth-scale", args.depth_scale), ("--gt-depth-scale", args.gt_depth_scale), ("--d-max", args.d_max))
    for option, value in scales:
        if value is not None and not (math.isfinite(value) and value > 0):
            p.error(f"{option} must be a positive number, got {value}")
    if args.surrogate is not None and not (math.isfinite(args.surrogate) and args.surrogate >= 0):
        p.error(f"--surrogate must be a number >= 0 (1.0 = AbsRel 0.08), got {args.surrogate}")
    for option, pattern in (("--rgb-glob", args.rgb_glob), ("--sparse-glob", args.sparse_glob),
                            ("--gt-glob", args.gt_glob)):  # fmt: skip
        try:
            check_name_pattern(pattern, option)
        except ValueError as err:
            p.error(str(err))
    check_output_path("--out", args.out, "a folder for table.md and results.json (created if missing)", folder=True)


def _check_sparse_source(
    p: CommandParser, args: argparse.Namespace, anchor_filter: TrustedAnchors | bool | None
) -> None:
    """Refuse a sparse input given twice (a folder and ``--sample-points``), or none at all.

    ``--sample-points`` draws the sparse input from the ground truth, so it takes no sparse folder and no anchor
    filter (it draws no LiDAR points); without it, ``--seed`` has nothing to seed and the sparse folder must exist.
    """
    if args.sample_points is not None:
        if args.sparse_dir is not None or args.sparse_glob is not None:
            given = "--sparse-dir" if args.sparse_dir is not None else "--sparse-glob"
            p.error(f"--sample-points draws the sparse input from the ground truth: drop {given}")
        if anchor_filter:
            p.error(
                f"--anchor-filter {args.anchor_filter} drops LiDAR points seen through edges; "
                "--sample-points draws none"
            )
        if not (args.data / args.gt_dir).is_dir():
            p.error(f"--sample-points draws from the ground truth, but {args.data / args.gt_dir} is not a folder")
    elif args.seed is not None:
        p.error("--seed seeds the draw of --sample-points N; it needs --sample-points")
    elif (args.data / args.rgb_dir).is_dir() and not (args.data / (args.sparse_dir or "sparse")).is_dir():
        name = args.sparse_dir or "sparse"
        p.error(
            f"--data {args.data} has no {name}/ folder of sparse depth: name its sub-folder with --sparse-dir DIR "
            "(KITTI: velodyne_raw), or draw the sparse input from the ground truth with --sample-points N (NYUv2: 500)"
        )


def _open_folder(
    p: CommandParser, args: argparse.Namespace, anchor_filter: TrustedAnchors | bool | None
) -> DepthFolder:
    """The :class:`~oasis_modules.data.DepthFolder` of ``--data``, its maps from ``--relative`` or ``--weights``.

    With ``--sample-points`` the ground-truth files are the frames (and their sparse input, replaced later).

    Raises:
        FileNotFoundError: for a frame without its RGB image or ground truth, with a hint at the name patterns.

    """
    from oasis_modules.data import DepthFolder
    from oasis_modules.data.crop import KITTI_CROP

    sampling = args.sample_points is not None
    relative = load_weights(args) if args.weights is not None else args.relative
    folder_args = {
        "depth_scale": (args.gt_depth_scale or args.depth_scale) if sampling else args.depth_scale,
        "gt_depth_scale": args.gt_depth_scale,
        "rgb_dir": args.rgb_dir,
        "sparse_dir": args.gt_dir if sampling else (args.sparse_dir or "sparse"),
        "gt_dir": args.gt_dir,
        "relative": relative,
        "relative_space": args.space if args.weights is None else None,
        "crop_size": KITTI_CROP if args.kitti_crop else None,
        "crop_mode": "bottom",
        "anchor_filter": anchor_filter or None,
        "rgb_glob": args.rgb_glob,
        "sparse_glob": args.gt_glob if sampling else args.sparse_glob,
        "gt_glob": args.gt_glob,
    }
    try:
        ds = DepthFolder(args.data, **folder_args)
    except FileNotFoundError as err:
        if not str(err).startswith(("no RGB image", "no ground truth")):
            raise
        raise FileNotFoundError(
            f"{err} Files named differently in each sub-folder are paired by --rgb-glob / --gt-glob / --sparse-glob "
            "(e.g. --rgb-glob 'rgb_*' --gt-glob 'sync_depth_*')."
        ) from err
    if not ds.has_gt:
        p.error(f"{args.data} has no {args.gt_dir}/ folder: there is nothing to score against (see --gt-dir)")
    return ds


def _with_inputs(p: CommandParser, args: argparse.Namespace, ds: DepthFolder) -> tuple[object, str, str, bool]:
    """``ds`` with its drawn sparse input and surrogate maps, the maps' space, their header text, and whether any.

    Raises a usage error for ``--checkpoint`` without maps and ``--surrogate-source`` without ``--surrogate``.
    """
    has_map = ds.relative_source is not None or args.surrogate is not None
    if args.checkpoint and not has_map:
        p.error(
            "--checkpoint needs relative maps (an OASIS-DC model reads one): pass --relative DIR, --weights FILE or "
            "--surrogate STRENGTH, or put them in DATA/relative"
        )
    space = ds.relative_space or args.space or "disparity"
    maps = f"relative maps: {space}"
    if not has_map:
        maps = (
            "no relative maps: only the classical fills, which read none, are scored; --relative, --weights or "
            "--surrogate add the aligned map, the Poisson prior and --checkpoint models"
        )
    if args.sample_points is not None:
        ds = _sampled(ds, args.sample_points, args.seed or 0)
    if args.surrogate is not None:
        ds, space = _surrogate(ds, args.surrogate, args.surrogate_source), "disparity"
        maps = f"relative maps: surrogate of strength {args.surrogate:g} made from the sparse input (leak-free)"
        if args.surrogate_source == "gt":
            maps = f"relative maps: surrogate of strength {args.surrogate:g}, ORACLE ({ORACLE_LABEL})"
    elif args.surrogate_source != "sparse":
        p.error("--surrogate-source needs --surrogate STRENGTH")
    return ds, space, maps, has_map


def _methods(
    args: argparse.Namespace, space: str, has_map: bool, anchor_filter: TrustedAnchors | bool | None
) -> tuple[dict[str, Method], str]:
    """The methods to score (the classical fills, the map's rows, the ``--checkpoint`` models) and the reference row.

    A checkpoint's own anchor filter is turned off where ``--anchor-filter`` is given: the folder already filtered
    the sparse input (``on``, ``geometry``), or the user turned the filter off.
    """
    models = {}
    for ckpt in args.checkpoint:
        from lightning_app.checkpoint_io import load_checkpoint

        module = load_checkpoint(ckpt)
        if anchor_filter is not None:
            module.model.anchor_filter = None
        models[f"OASIS-DC ({Path(ckpt).name})"] = module.model
    methods = method_table(args.d_max, space, models, with_map=has_map)
    reference = "Poisson prior (training-free)"
    if args.surrogate is not None and args.surrogate_source == "gt":
        methods, reference = _label_oracle(methods), f"{reference} [oracle structure]"
    return methods, reference


def _nothing_scored(data: Path, skipped: list, no_gt: list) -> ValueError:
    """The error of a run that scored no frame, with the first skipped frame's reason and the frames without truth."""
    why = f"; skipped: {skipped[0][0]}: {skipped[0][1]}" + (", ..." if len(skipped) > 1 else "") if skipped else ""
    empty = f", {len(no_gt)} without a valid ground-truth pixel" if no_gt else ""
    return ValueError(
        f"no frame of {str(data)!r} could be scored ({len(skipped)} skipped{why}{empty}); nothing was written."
    )


@dataclasses.dataclass
class _NotScored:
    """The frames a run leaves out, each kind listed in the header above the table."""

    unmatched: list[str]
    """Ground-truth frames without a sparse map (none with ``--sample-points``, which draws the sparse input)."""
    sparse_dir: Path
    """Where those sparse maps were looked for."""
    no_gt: list = dataclasses.field(default_factory=list)
    """Frames whose ground truth has no valid pixel (filled in by ``evaluate_dataset``)."""
    skipped: list[tuple[str, str]] = dataclasses.field(default_factory=list)
    """``(frame, reason)`` of the frames ``--on-error skip`` left out (filled in by ``evaluate_dataset``)."""


def _header(
    args: argparse.Namespace, maps: str, anchor_filter: TrustedAnchors | bool | None, not_scored: _NotScored
) -> str:
    """The text above the table: the data and its maps, then the frames left out and why."""
    from oasis_modules.data.crop import KITTI_CROP

    if anchor_filter:
        maps += f"; sparse points seen through foreground edges dropped ({anchor_filter!r})"
    if args.sample_points is not None:
        maps += f"; sparse input: {args.sample_points} points drawn from the ground truth (seed {args.seed or 0})"
    if args.kitti_crop:
        maps += f"; KITTI crop {KITTI_CROP[1]}x{KITTI_CROP[0]} (bottom centre)"
    header = f"Data: {args.data} ({maps})\n\n"
    unmatched, no_gt, skipped = not_scored.unmatched, not_scored.no_gt, not_scored.skipped
    if unmatched:
        shown = ", ".join(unmatched[:10]) + (", ..." if len(unmatched) > 10 else "")
        header += f"Not scored: {len(unmatched)} ground-truth frame(s) without a sparse map in "
        header += f"{not_scored.sparse_dir}: {shown}\n\n"
    if no_gt:
        shown = ", ".join(map(str, no_gt[:10])) + (", ..." if len(no_gt) > 10 else "")
        header += f"Not scored: {len(no_gt)} frame(s) whose ground truth has no valid pixel (all zero): {shown}\n\n"
    if skipped:
        header += f"Skipped {len(skipped)} frame(s) (--on-error skip): " + "; ".join(f"{k}: {r}" for k, r in skipped)
        header += "\n\n"
    return header


def evaluate_main(argv: list[str]) -> int:
    """``oasis-dc evaluate``: score every method on a dataset; print the table and write it to ``--out``.

    Args:
        argv: the command's arguments, after ``evaluate``.

    Returns:
        0 once the tables are written; a user error exits with status 2 (:class:`CommandParser`).

    Raises:
        ValueError: if no frame could be scored (the first skipped frame's reason is named); nothing is written.

    """
    p = _parser()
    args = p.parse_args(argv)
    _check_values(p, args)
    anchor_filter = build_anchor_filter(p, args)
    _check_sparse_source(p, args, anchor_filter)
    ds = _open_folder(p, args, anchor_filter)
    not_scored = _NotScored([] if args.sample_points is not None else ds.unmatched_gt, ds.sparse_dir)
    ds, space, maps, has_map = _with_inputs(p, args, ds)
    methods, reference = _methods(args, space, has_map, anchor_filter)
    frames = args.frames or 0
    per_frame: list | None = [] if frames > 0 else None
    results = evaluate_dataset(
        ds,
        methods,
        args.limit,
        on_error=args.on_error,
        skipped=not_scored.skipped,
        per_frame=per_frame,
        no_gt=not_scored.no_gt,
    )
    if not results:
        raise _nothing_scored(args.data, not_scored.skipped, not_scored.no_gt)
    header = _header(args, maps, anchor_filter, not_scored)
    try:
        md, js = write_results(
            args.out, results, header=header, reference=reference, per_frame=per_frame, frames=frames
        )
    except OSError as err:  # the system names a hidden temporary file: name the option and the folder instead
        p.error(f"--out: cannot write table.md and results.json in {str(args.out)!r} ({err.strerror or err})")
    print(report_text(results, header, reference, per_frame=per_frame, frames=frames))
    print(f"wrote {md} and {js}" + (f" and {args.out / 'per_frame.json'}" if per_frame is not None else ""))
    return 0
