"""``oasis-dc evaluate``: every completion method on a dataset, one table of errors and run times.

The methods: nearest-neighbour fill, Laplace (harmonic) interpolation, a morphological fill in the style of IP-Basic
(none of these look at the image or the monocular map), the monocular map after scale-and-shift alignment to the
sparse points, the Poisson prior, and any fitted OASIS-DC models. Errors are the KITTI devkit's (per image over its
valid ground truth, then averaged over images), in metres here; run times are per frame, medians, on the CPU unless
the models were moved elsewhere.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import torch

from lightning_app.writer import atomic_write
from oasis_modules import PoissonPrior, align_scale_shift
from oasis_modules.alignment import MIN_DEPTH
from oasis_modules.baselines import laplace_fill, morphological_fill, nearest_fill
from oasis_modules.metrics import KITTIMetrics, valid_depth_mask

__all__ = ["CLASSICAL_METHODS", "evaluate_dataset", "evaluate_main", "format_table", "method_table"]

Method = Callable[[dict], torch.Tensor]

CLASSICAL_METHODS = ("nearest-neighbour fill", "Laplace interpolation", "morphological fill (IP-Basic style)")


def method_table(d_max: float, space: str = "disparity", models: dict | None = None) -> dict[str, Method]:
    """The methods, in table order; each maps a batch of one frame to ``(1, 1, H, W)`` depth in metres."""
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
) -> dict[str, dict]:
    """Run every method on every frame (up to ``limit``); per method: RMSE, MAE (m, per-image mean), time (s).

    The errors are :class:`~oasis_modules.metrics.KITTIMetrics` (the devkit convention), converted to metres. A
    frame that a method refuses (a ``ValueError``: too few sparse points, a constant or non-finite map) stops the run
    with an error naming the frame and the method (``on_error="stop"``), or, with ``on_error="skip"``, is left out
    for every method (so that all rows score the same frames) and its key and reason are appended to ``skipped``.
    """
    if on_error not in ("stop", "skip"):
        raise ValueError(f"on_error must be 'stop' or 'skip', got {on_error!r}.")
    n = len(dataset) if limit is None else min(limit, len(dataset))
    scores = {name: KITTIMetrics(clamp_pred=MIN_DEPTH) for name in methods}
    times: dict[str, list[float]] = {name: [] for name in methods}
    for i in range(n):
        item = dataset[i]
        if "relative" not in item or "gt" not in item:
            raise ValueError(f"frame {item.get('key', i)!r} needs both a relative map and ground truth to be scored.")
        batch = {k: (v.unsqueeze(0) if isinstance(v, torch.Tensor) else v) for k, v in item.items()}
        if not bool(valid_depth_mask(batch["gt"]).any()):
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
            if skipped is not None:
                skipped.append((item.get("key", i), " ".join(str(err).split())))
            continue
        for name, pred in preds.items():
            times[name].append(spent[name])
            scores[name].update(pred, batch["gt"])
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


def format_table(results: dict[str, dict], reference: str = "Poisson prior (training-free)") -> str:
    """A Markdown table of the results, with each method's RMSE relative to ``reference``."""
    ref = results.get(reference, {}).get("rmse_m")
    lines = [
        "| method | RMSE [m] | MAE [m] | RMSE / prior | time per frame [ms] |",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    for name, r in results.items():
        ratio = f"{r['rmse_m'] / ref:.2f}" if ref else "-"
        lines.append(
            f"| {name} | {r['rmse_m']:.3f} | {r['mae_m']:.3f} | {ratio} | {1e3 * r['seconds_per_frame']:.0f} |"
        )
    return "\n".join(lines) + "\n"


def write_results(
    out: Path, results: dict[str, dict], header: str = "", reference: str = "Poisson prior (training-free)"
) -> tuple[Path, Path]:
    """``table.md`` and ``results.json`` in ``out``, atomically."""
    out.mkdir(parents=True, exist_ok=True)
    table = header + format_table(results, reference)
    md = atomic_write(out / "table.md", lambda f: f.write(table.encode()))
    js = atomic_write(out / "results.json", lambda f: f.write(json.dumps(results, indent=2).encode()))
    return md, js


ORACLE_LABEL = "oracle structure: surrogate map made from the ground truth, an upper bound, not a result"
"""How ``--surrogate-source gt`` labels the table header and every row that uses the map."""


def _surrogate(dataset, strength: float, source: str = "sparse"):
    """``dataset`` with ``relative`` replaced by :func:`~oasis_modules.synthetic.surrogate_relative_map`.

    Frame ``i`` is seeded with ``i``; with ``source="sparse"`` (the default) the ground truth is not even passed on.
    """
    from oasis_modules.synthetic import surrogate_relative_map

    class _WithSurrogate(torch.utils.data.Dataset):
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


def evaluate_main(argv: list[str]) -> int:
    """Parse the options of ``oasis-dc evaluate`` and print (and write) the table."""
    p = argparse.ArgumentParser(prog="oasis-dc evaluate", description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, type=Path, help="a DepthFolder: rgb/, sparse/, gt/, optional relative/")
    p.add_argument("--depth-scale", type=float, default=256.0, help="PNG value per metre of sparse/ (and gt/)")
    p.add_argument("--gt-depth-scale", type=float, default=None, help="the same for gt/ if it differs")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--relative", type=Path, help="a folder of precomputed relative maps (default: data/relative)")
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
    p.add_argument("--space", choices=("disparity", "depth"), default=None, help="the maps' space")
    p.add_argument("--checkpoint", action="append", default=[], help="a fitted OASIS-DC checkpoint (repeatable)")
    p.add_argument("--d-max", type=float, default=80.0, help="largest depth in metres")
    p.add_argument("--limit", type=int, default=None, help="at most this many frames")
    p.add_argument(
        "--on-error",
        choices=("stop", "skip"),
        default="stop",
        help="a frame a method refuses (too few points, a bad map): stop naming it (default), or skip it for every "
        "method and list it",
    )
    p.add_argument("--out", type=Path, default=Path("outputs/evaluate"), help="where table.md and results.json go")
    from lightning_app.complete import _anchor_filter, _anchor_options

    _anchor_options(p)
    args = p.parse_args(argv)
    anchor_filter = _anchor_filter(p, args)
    from oasis_modules.data import DepthFolder

    relative = args.relative
    if args.weights is not None:
        from oasis_modules.mde import load_depth_anything_v2

        relative = load_depth_anything_v2(args.weights)
    ds = DepthFolder(
        args.data,
        depth_scale=args.depth_scale,
        gt_depth_scale=args.gt_depth_scale,
        relative=relative,
        relative_space=args.space if args.weights is None else None,
        anchor_filter=anchor_filter or None,
    )
    if not ds.has_gt:
        p.error(f"{args.data} has no gt/ folder: there is nothing to score against")
    space = ds.relative_space or args.space or "disparity"
    maps = f"relative maps: {space}"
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
    methods = method_table(args.d_max, space, models)
    reference = "Poisson prior (training-free)"
    if args.surrogate is not None and args.surrogate_source == "gt":
        methods, reference = _label_oracle(methods), f"{reference} [oracle structure]"
    skipped: list = []
    results = evaluate_dataset(ds, methods, args.limit, on_error=args.on_error, skipped=skipped)
    if anchor_filter:
        maps += f"; sparse points seen through foreground edges dropped ({anchor_filter!r})"
    header = f"Data: {args.data} ({maps})\n\n"
    if skipped:
        header += f"Skipped {len(skipped)} frame(s) (--on-error skip): " + "; ".join(f"{k}: {r}" for k, r in skipped)
        header += "\n\n"
    md, js = write_results(args.out, results, header=header, reference=reference)
    print(header + format_table(results, reference))
    print(f"wrote {md} and {js}")
    return 0
