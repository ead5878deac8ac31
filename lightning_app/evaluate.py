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
import json
import math
import statistics
import time
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from lightning_app.cli import DefaultsHelpFormatter, check_output_path

if TYPE_CHECKING:  # torch and the package are imported where they are used: ``evaluate --help`` does not wait
    import torch

__all__ = [
    "CLASSICAL_METHODS",
    "evaluate_dataset",
    "evaluate_main",
    "format_per_frame",
    "format_table",
    "method_table",
]

Method = Callable[[dict], "torch.Tensor"]

CLASSICAL_METHODS = ("nearest-neighbour fill", "Laplace interpolation", "morphological fill (IP-Basic style)")


def method_table(
    d_max: float, space: str = "disparity", models: dict | None = None, *, with_map: bool = True
) -> dict[str, Method]:
    """The methods, in table order; each maps a batch of one frame to ``(1, 1, H, W)`` depth in metres.

    Args:
        d_max: largest depth in metres.
        space: the relative maps' space, ``"disparity"`` or ``"depth"``.
        models: fitted models by row name, called as ``model(image, sparse, relative)``.
        with_map: ``False`` keeps only the :data:`CLASSICAL_METHODS`, which read no relative map.

    Raises:
        ValueError: for ``models`` with ``with_map=False`` (a model reads the map).

    """
    from oasis_modules import PoissonPrior, align_scale_shift
    from oasis_modules.baselines import laplace_fill, morphological_fill, nearest_fill

    if not with_map and models:
        raise ValueError("the OASIS-DC models read a relative map: they need with_map=True.")
    prior = PoissonPrior(space=space, d_max=d_max)

    def aligned(b):
        return align_scale_shift(b["relative"], b["sparse"], space=space, d_max=d_max)[0]

    methods: dict[str, Method] = {
        CLASSICAL_METHODS[0]: lambda b: nearest_fill(b["sparse"]),
        CLASSICAL_METHODS[1]: lambda b: laplace_fill(b["sparse"]),
        CLASSICAL_METHODS[2]: lambda b: morphological_fill(b["sparse"], d_max=max(100.0, d_max)),
        "aligned monocular map": aligned,
        "Poisson prior (training-free)": lambda b: prior(b["relative"], b["sparse"]).clamp(0, d_max),
    }
    if not with_map:
        return {name: methods[name] for name in CLASSICAL_METHODS}
    for name, model in (models or {}).items():
        methods[name] = lambda b, m=model: m(b["image"], b["sparse"], b["relative"]).depth
    return methods


def evaluate_dataset(
    dataset,
    methods: dict[str, Method],
    limit: int | None = None,
    *,
    on_error: str = "stop",
    skipped: list | None = None,
    per_frame: list | None = None,
    no_gt: list | None = None,
) -> dict[str, dict]:
    """Run every method on every frame (up to ``limit``); per method: RMSE, MAE (m, per-image mean), time (s).

    The errors are :class:`~oasis_modules.metrics.KITTIMetrics` (the devkit convention), converted to metres. A
    frame that cannot be read as a sample (a ``ValueError`` or ``OSError`` of the dataset: a relative map with a NaN,
    a truncated or missing map file, a sparse draw the frame cannot give) or that a method refuses (a ``ValueError``:
    too few sparse points, a constant or non-finite map) stops the run with an error naming the frame and its file or
    method (``on_error="stop"``), or, with ``on_error="skip"``, is left out for every method (so that all rows score
    the same frames) and its key and reason are appended to ``skipped``. Every frame needs ground truth, and a
    relative map unless all the methods are :data:`CLASSICAL_METHODS`; a frame without either always stops the run. A
    frame whose ground truth has no valid pixel (all zero) cannot be scored: it is left out, and its key appended to
    ``no_gt``.

    Args:
        dataset: frames as :class:`~oasis_modules.data.DepthCompletionDataset` samples (``image``, ``sparse``,
            ``gt``, ``relative``, ``key``).
        methods: rows by name, see :func:`method_table`.
        limit: score at most this many frames; ``None`` for all.
        on_error: ``"stop"`` or ``"skip"``, see above.
        skipped: a list that receives ``(key, reason)`` of each skipped frame.
        per_frame: a list that receives, for each scored frame, ``{"key", "points", "rmse_m", "mae_m"}`` (the last
            two by method; ``points`` is the number of valid sparse points).
        no_gt: a list that receives the key of each frame left out for ground truth without a valid pixel.

    Returns:
        Per method: ``rmse_m``, ``mae_m``, ``seconds_per_frame`` (median) and ``frames``.

    Raises:
        ValueError: on a bad ``on_error``, a frame without ground truth (or without a map a method needs), or a
            frame a method refuses with ``on_error="stop"``.
        OSError: for a frame file that cannot be read, with ``on_error="stop"``.

    """
    import torch

    from oasis_modules.alignment import MIN_DEPTH
    from oasis_modules.metrics import KITTIMetrics, valid_depth_mask

    if on_error not in ("stop", "skip"):
        raise ValueError(f"on_error must be 'stop' or 'skip', got {on_error!r}.")
    n = len(dataset) if limit is None else min(limit, len(dataset))
    scores = {name: KITTIMetrics(clamp_pred=MIN_DEPTH) for name in methods}
    times: dict[str, list[float]] = {name: [] for name in methods}
    needs_map = any(name not in CLASSICAL_METHODS for name in methods)

    def skip(key, err: BaseException) -> None:
        if skipped is not None:
            skipped.append((key, " ".join(str(err).split()) or type(err).__name__))

    for i in range(n):
        try:
            item = dataset[i]
        except (ValueError, OSError) as err:  # the dataset's errors name the frame and its file
            if on_error == "stop":
                raise
            skip(_frame_key(dataset, i), err)
            continue
        if "gt" not in item or (needs_map and "relative" not in item):
            what = "both a relative map and ground truth" if needs_map else "ground truth"
            raise ValueError(f"frame {item.get('key', i)!r} needs {what} to be scored.")
        batch = {k: (v.unsqueeze(0) if isinstance(v, torch.Tensor) else v) for k, v in item.items()}
        if not bool(valid_depth_mask(batch["gt"]).any()):
            if no_gt is not None:
                no_gt.append(item.get("key", i))
            continue
        preds, spent = {}, {}
        try:
            for name, fn in methods.items():
                t0 = time.perf_counter()
                try:
                    with torch.no_grad():
                        preds[name] = fn(batch)
                except ValueError as err:  # name the frame: the user can fix or remove that file
                    raise ValueError(f"frame {item.get('key', i)!r}, method {name!r}: {err}") from err
                spent[name] = time.perf_counter() - t0
        except ValueError as err:
            if on_error == "stop":
                raise
            skip(item.get("key", i), err)
            continue
        for name, pred in preds.items():
            times[name].append(spent[name])
            scores[name].update(pred, batch["gt"])
        if per_frame is not None:
            per_frame.append(_frame_errors(item.get("key", i), batch, preds))
    out = {}
    for name, metric in scores.items():
        if not times[name]:
            continue
        result = metric.compute()
        out[name] = {
            "rmse_m": float(result["rmse_mm"]) / 1000.0,
            "mae_m": float(result["mae_mm"]) / 1000.0,
            "seconds_per_frame": statistics.median(times[name]),
            "frames": len(times[name]),
        }
    return out


def _frame_key(dataset, i: int):
    """The key of frame ``i`` of ``dataset`` without reading it (its index where the dataset has no ``keys``)."""
    keys = getattr(dataset, "keys", None)
    return keys[i] if isinstance(keys, list) and i < len(keys) else i


def _frame_errors(key, batch: dict, preds: dict[str, torch.Tensor]) -> dict:
    """One frame's RMSE and MAE (m) by method, as :class:`~oasis_modules.metrics.KITTIMetrics` scores them."""
    import torch

    from oasis_modules.alignment import MIN_DEPTH
    from oasis_modules.metrics import KITTIMetrics

    rmse, mae = {}, {}
    for name, pred in preds.items():
        metric = KITTIMetrics(clamp_pred=MIN_DEPTH)
        metric.update(pred, batch["gt"])
        result = metric.compute()
        rmse[name], mae[name] = float(result["rmse_mm"]) / 1000.0, float(result["mae_mm"]) / 1000.0
    sparse = batch["sparse"]
    points = int(((sparse > 0) & torch.isfinite(sparse)).sum())
    return {"key": str(key), "points": points, "rmse_m": rmse, "mae_m": mae}


def format_table(results: dict[str, dict], reference: str = "Poisson prior (training-free)") -> str:
    """A Markdown table of the results, with each method's RMSE relative to ``reference``.

    Without a ``reference`` row (e.g. only the classical fills were scored) the ratio column is left out.
    """
    ref = results.get(reference, {}).get("rmse_m")
    has_ref = reference in results
    ratio_head, ratio_rule = (" RMSE / prior |", " ---: |") if has_ref else ("", "")
    lines = [
        f"| method | RMSE [m] | MAE [m] |{ratio_head} time per frame [ms] |",
        f"| --- | ---: | ---: |{ratio_rule} ---: |",
    ]
    for name, r in results.items():
        ratio = (f" {r['rmse_m'] / ref:.2f} |" if ref else " - |") if has_ref else ""
        lines.append(f"| {name} | {r['rmse_m']:.3f} | {r['mae_m']:.3f} |{ratio} {1e3 * r['seconds_per_frame']:.0f} |")
    return "\n".join(lines) + "\n"


def format_per_frame(per_frame: list[dict], rows: int) -> str:
    """A Markdown table of the first ``rows`` frames of ``per_frame`` (see :func:`evaluate_dataset`): RMSE by method.

    Returns ``""`` for ``rows <= 0`` or no frame.
    """
    if rows <= 0 or not per_frame:
        return ""
    names = list(per_frame[0]["rmse_m"])
    shown = per_frame[:rows]
    lines = [
        f"Per frame: RMSE [m], the first {len(shown)} of {len(per_frame)} scored frame(s)",
        "",
        "| frame | sparse points | " + " | ".join(names) + " |",
        "| --- | ---: | " + " | ".join("---:" for _ in names) + " |",
    ]
    for row in shown:
        values = " | ".join(f"{row['rmse_m'][n]:.3f}" for n in names)
        lines.append(f"| {row['key']} | {row['points']} | {values} |")
    return "\n".join(lines) + "\n"


def _report(
    results: dict[str, dict],
    header: str = "",
    reference: str = "Poisson prior (training-free)",
    *,
    per_frame: list[dict] | None = None,
    frames: int = 0,
) -> str:
    """The text of ``table.md``: ``header``, :func:`format_table` and, with ``per_frame``, :func:`format_per_frame`."""
    text = header + format_table(results, reference)
    if per_frame is not None and frames > 0:
        text += "\n" + format_per_frame(per_frame, frames)
    return text


def write_results(
    out: Path,
    results: dict[str, dict],
    header: str = "",
    reference: str = "Poisson prior (training-free)",
    *,
    per_frame: list[dict] | None = None,
    frames: int = 0,
) -> tuple[Path, Path]:
    """``table.md`` and ``results.json`` in ``out``, atomically.

    With ``per_frame`` (see :func:`evaluate_dataset`) ``table.md`` ends with the first ``frames`` of them
    (:func:`format_per_frame`) and ``per_frame.json`` holds them all.
    """
    from oasis_modules.mde.maps_io import atomic_write

    out.mkdir(parents=True, exist_ok=True)
    table = _report(results, header, reference, per_frame=per_frame, frames=frames)
    if per_frame is not None and frames > 0:
        atomic_write(out / "per_frame.json", lambda f: f.write(json.dumps(per_frame, indent=2).encode()))
    md = atomic_write(out / "table.md", lambda f: f.write(table.encode()))
    js = atomic_write(out / "results.json", lambda f: f.write(json.dumps(results, indent=2).encode()))
    return md, js


ORACLE_LABEL = "oracle structure: surrogate map made from the ground truth, an upper bound, not a result"
"""How ``--surrogate-source gt`` labels the table header and every row that uses the map."""


def _surrogate(dataset, strength: float, source: str = "sparse"):
    """``dataset`` with ``relative`` replaced by :func:`~oasis_modules.synthetic.surrogate_relative_map`.

    Frame ``i`` is seeded with ``i``; with ``source="sparse"`` (the default) the ground truth is not even passed on.
    """
    import torch

    from oasis_modules.synthetic import surrogate_relative_map

    class _WithSurrogate(torch.utils.data.Dataset):
        keys = getattr(dataset, "keys", None)

        def __len__(self):
            return len(dataset)

        def __getitem__(self, i):
            item = dict(dataset[i])
            gt = item["gt"][None] if source == "gt" else None
            item["relative"] = surrogate_relative_map(item["sparse"][None], strength, i, source=source, gt=gt)[0]
            return item

    return _WithSurrogate()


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

    class _WithSamples(torch.utils.data.Dataset):
        keys = getattr(dataset, "keys", None)

        def __len__(self):
            return len(dataset)

        def __getitem__(self, i):
            item = dict(dataset[i])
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

    return _WithSamples()


_GLOB_HELP = (
    "a file-name pattern with one * that stands for the frame's name, pairing files named differently in each "
    "sub-folder (e.g. --rgb-glob 'rgb_*' --gt-glob 'sync_depth_*' pairs rgb_00050.jpg with sync_depth_00050.png); "
    "without a suffix any suffix is taken; default: the frame's name itself"
)


def evaluate_main(argv: list[str]) -> int:
    """Parse the options of ``oasis-dc evaluate`` and print (and write) the table."""
    p = argparse.ArgumentParser(
        prog="oasis-dc evaluate",
        description=__doc__.splitlines()[0].replace("``", ""),
        formatter_class=DefaultsHelpFormatter,
    )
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
    from lightning_app.complete import (
        _anchor_filter,
        _anchor_options,
        _check_weights_options,
        _load_weights,
        _weights_options,
    )

    _weights_options(p)
    _anchor_options(p)
    args = p.parse_args(argv)
    _check_weights_options(p, args)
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
    from oasis_modules.data.folder import check_name_pattern

    for option, pattern in (("--rgb-glob", args.rgb_glob), ("--sparse-glob", args.sparse_glob),
                            ("--gt-glob", args.gt_glob)):  # fmt: skip
        try:
            check_name_pattern(pattern, option)
        except ValueError as err:
            p.error(str(err))
    frames = args.frames or 0
    check_output_path("--out", args.out, "a folder for table.md and results.json (created if missing)", folder=True)
    anchor_filter = _anchor_filter(p, args)
    sampling = args.sample_points is not None
    if sampling:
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
    from oasis_modules.data import DepthFolder
    from oasis_modules.data.crop import KITTI_CROP

    relative = args.relative
    if args.weights is not None:
        relative = _load_weights(args)
    gt_scale = args.gt_depth_scale or args.depth_scale
    folder_args = {
        "depth_scale": gt_scale if sampling else args.depth_scale,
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
    unmatched, sparse_dir = ([] if sampling else ds.unmatched_gt), ds.sparse_dir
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
    if sampling:
        seed = args.seed or 0
        ds = _sampled(ds, args.sample_points, seed)
    if args.surrogate is not None:
        ds, space = _surrogate(ds, args.surrogate, args.surrogate_source), "disparity"
        maps = f"relative maps: surrogate of strength {args.surrogate:g} made from the sparse input (leak-free)"
        if args.surrogate_source == "gt":
            maps = f"relative maps: surrogate of strength {args.surrogate:g}, ORACLE ({ORACLE_LABEL})"
    elif args.surrogate_source != "sparse":
        p.error("--surrogate-source needs --surrogate STRENGTH")
    models = {}
    for ckpt in args.checkpoint:
        from lightning_app.module import load_checkpoint

        module = load_checkpoint(ckpt)
        if anchor_filter is not None:  # the folder already filtered (on) or the user turned it off
            module.model.anchor_filter = None
        models[f"OASIS-DC ({Path(ckpt).name})"] = module.model
    methods = method_table(args.d_max, space, models, with_map=has_map)
    reference = "Poisson prior (training-free)"
    if args.surrogate is not None and args.surrogate_source == "gt":
        methods, reference = _label_oracle(methods), f"{reference} [oracle structure]"
    skipped: list = []
    no_gt: list = []
    per_frame: list | None = [] if frames > 0 else None
    results = evaluate_dataset(
        ds, methods, args.limit, on_error=args.on_error, skipped=skipped, per_frame=per_frame, no_gt=no_gt
    )
    if not results:
        why = f"; skipped: {skipped[0][0]}: {skipped[0][1]}" + (", ..." if len(skipped) > 1 else "") if skipped else ""
        empty = f", {len(no_gt)} without a valid ground-truth pixel" if no_gt else ""
        raise ValueError(
            f"no frame of {str(args.data)!r} could be scored ({len(skipped)} skipped{why}{empty}); nothing was written."
        )
    if anchor_filter:
        maps += f"; sparse points seen through foreground edges dropped ({anchor_filter!r})"
    if sampling:
        maps += f"; sparse input: {args.sample_points} points drawn from the ground truth (seed {seed})"
    if args.kitti_crop:
        maps += f"; KITTI crop {KITTI_CROP[1]}x{KITTI_CROP[0]} (bottom centre)"
    header = f"Data: {args.data} ({maps})\n\n"
    if unmatched:
        shown = ", ".join(unmatched[:10]) + (", ..." if len(unmatched) > 10 else "")
        header += f"Not scored: {len(unmatched)} ground-truth frame(s) without a sparse map in {sparse_dir}: {shown}"
        header += "\n\n"
    if no_gt:
        shown = ", ".join(map(str, no_gt[:10])) + (", ..." if len(no_gt) > 10 else "")
        header += f"Not scored: {len(no_gt)} frame(s) whose ground truth has no valid pixel (all zero): {shown}\n\n"
    if skipped:
        header += f"Skipped {len(skipped)} frame(s) (--on-error skip): " + "; ".join(f"{k}: {r}" for k, r in skipped)
        header += "\n\n"
    try:
        md, js = write_results(
            args.out, results, header=header, reference=reference, per_frame=per_frame, frames=frames
        )
    except OSError as err:  # the system names a hidden temporary file: name the option and the folder instead
        p.error(f"--out: cannot write table.md and results.json in {str(args.out)!r} ({err.strerror or err})")
    print(_report(results, header, reference, per_frame=per_frame, frames=frames))
    print(f"wrote {md} and {js}" + (f" and {args.out / 'per_frame.json'}" if per_frame is not None else ""))
    return 0
