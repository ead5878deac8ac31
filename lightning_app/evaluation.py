"""Evaluation tables: every completion method on a dataset, KITTI-devkit errors per frame, Markdown and JSON.

:func:`method_table` lists the methods (the classical fills, the aligned monocular map, the Poisson prior and fitted
models), :func:`evaluate_dataset` scores them frame by frame, :func:`format_table` / :func:`format_per_frame` /
:func:`write_results` present the scores, and :func:`metrics_table` prints a Lightning stage's logged metrics.
``oasis-dc evaluate`` and the demo build on these.
"""

from __future__ import annotations

import json
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import torch

__all__ = [
    "CLASSICAL_METHODS",
    "Method",
    "evaluate_dataset",
    "format_per_frame",
    "format_table",
    "method_table",
    "metrics_table",
    "report_text",
    "write_results",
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


def report_text(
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
    table = report_text(results, header, reference, per_frame=per_frame, frames=frames)
    if per_frame is not None and frames > 0:
        atomic_write(out / "per_frame.json", lambda f: f.write(json.dumps(per_frame, indent=2).encode()))
    md = atomic_write(out / "table.md", lambda f: f.write(table.encode()))
    js = atomic_write(out / "results.json", lambda f: f.write(json.dumps(results, indent=2).encode()))
    return md, js


def _rounded(name: str, value: float) -> str:
    """``1537.6`` for a ``*_mm`` metric (0.1 mm), ``12.35`` for ``*_1km``, 4 significant digits for anything else."""
    if name.endswith("_mm"):
        return f"{value:.1f}"
    if name.endswith("_1km"):
        return f"{value:.2f}"
    return f"{value:.4g}"


def metrics_table(metrics: dict[str, Any], stage: str) -> str:
    """The metrics of ``validate`` or ``test`` as a short table, rounded (lengths in mm to 0.1 mm, also in metres).

    Args:
        metrics: the logged metrics (``trainer.callback_metrics``); those of other stages are left out.
        stage: ``"val"`` or ``"test"``.

    Examples:
        >>> print(metrics_table({"val/rmse_mm": 1537.6268, "val/irmse_1km": 3.14159, "train/loss": 1.0}, "val"))
        val metric      value
        val/irmse_1km    3.14
        val/rmse_mm    1537.6  (1.538 m)

    """
    rows = []
    for name in sorted(k for k in metrics if k.startswith(f"{stage}/")):
        value = float(metrics[name])
        metres = f"  ({value / 1000.0:.3f} m)" if name.endswith("_mm") else ""
        rows.append((name, _rounded(name, value), metres))
    if not rows:
        return f"{stage}: no metrics were logged"
    width = max(len(f"{stage} metric"), *(len(n) for n, _, _ in rows))
    digits = max(len("value"), *(len(v) for _, v, _ in rows))
    lines = [f"{f'{stage} metric':<{width}}  {'value':>{digits}}"]
    lines += [f"{n:<{width}}  {v:>{digits}}{m}" for n, v, m in rows]
    return "\n".join(lines)
