"""``oasis-dc demo``: the whole method on generated street scenes, in a few minutes on a CPU, without any download.

It generates training and held-out KITTI-like street scenes (ray-cast geometry, simulated 64-beam LiDAR with
parallax and noise, and a *simulated* monocular map calibrated to a zero-shot AbsRel of 0.08: no network weights are
used), then

1. solves the Poisson prior on a held-out frame and prints the solver's own convergence report (its iterations and
   the relative residual of the solution it returns),
2. fine-tunes OASIS-DC on 1 and on 10 training frames,
3. scores every method on the held-out frames (nearest-neighbour, Laplace, morphological fill, the aligned monocular
   map, the training-free Poisson prior, OASIS-DC 1-shot and 10-shot),
4. writes the table (``table.md``, ``results.json``) and a figure (``figure.png``: RGB, sparse input, monocular map,
   ground truth, prior, OASIS-DC 1-shot and 10-shot with their RMSE on the frame, the 10-shot error; colour bars in
   metres, grey where there is no value) to the output folder, which it names at the end.

With ``--seeds`` it repeats steps 2 and 3 for every seed (each seed generates its own scenes, draws its own subsets
and initialises its own models, as ``--seed`` does) and reports the mean and the sample standard deviation over the
seeds. It prints one line per phase as it goes, with the time elapsed, and during each fine-tuning a step counter
every ~10 % of its steps (plain flushed lines, which read well through ``| tee``).

Everything here is a simulation: the numbers show that the machinery works, not how it does on real data.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

from lightning_app.commands._args import CommandParser, DefaultsHelpFormatter, check_output_path

if TYPE_CHECKING:  # numpy, OpenCV and torch are imported where they are used: ``demo --help`` does not wait for them
    import numpy as np
    import torch

__all__ = ["main"]

_PRIOR = "Poisson prior (training-free)"
_FAST_TIME = "about 10 s on a 2-core CPU, 5 s of it loading torch and Lightning (measured: 9 s)"
"""What ``demo --fast`` takes, measured with ``time oasis-dc demo --fast`` (niced, one torch thread)."""
_ERROR_MAX_M = 5.0


class _Progress:
    """Numbered phase lines with the time since the start, flushed at once (``make demo | tee log`` shows them)."""

    def __init__(self, phases: int):
        self.phases, self.done, self.t0 = phases, 0, time.perf_counter()

    def phase(self, text: str) -> None:
        self.done += 1
        self.line(f"[{self.done}/{self.phases} {self.elapsed():.0f} s] {text}")

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    @staticmethod
    def line(text: str = "") -> None:
        print(text, flush=True)


class _StepCounter:
    """A flushed ``step k/N`` line every ~10 % of a fine-tuning's ``total`` steps, with the seconds since its start.

    :meth:`counting` counts the optimiser steps of the ``with`` block through torch's global optimiser-step hook
    (``torch.optim.optimizer.register_optimizer_step_post_hook``), removed on exit: the recipe's ``finetune`` builds
    its own Trainer and takes no callbacks, so the counter watches the one optimiser step each training step makes.
    """

    def __init__(self, total: int, line: Callable[[str], None], indent: str = "      "):
        self.total, self.line, self.indent = int(total), line, indent
        self.every = max(1, round(self.total / 10))
        self.count, self.t0 = 0, time.perf_counter()

    def advance(self) -> None:
        """Count one step; print its line at every ``every``-th step and at the last."""
        self.count += 1
        if self.count <= self.total and (self.count % self.every == 0 or self.count == self.total):
            seconds = time.perf_counter() - self.t0
            percent = 100 * self.count / max(self.total, 1)
            self.line(f"{self.indent}step {self.count}/{self.total} ({percent:.0f} %), {seconds:.0f} s")

    @contextlib.contextmanager
    def counting(self) -> Iterator[_StepCounter]:
        from torch.optim.optimizer import register_optimizer_step_post_hook

        self.count, self.t0 = 0, time.perf_counter()
        handle = register_optimizer_step_post_hook(lambda optimizer, args, kwargs: self.advance())
        try:
            yield self
        finally:
            handle.remove()


@contextlib.contextmanager
def _quiet_trainer() -> Iterator[None]:
    """Keep the Trainer's own chatter out of the demo's progress lines.

    The demo prints its phases and a step counter; Lightning would add, per fine-tuning, its accelerator lines ("GPU
    available: False ..."), "`Trainer.fit` stopped: `max_steps=...` reached." (info messages: the counter already
    says both) and the messages the command line silences too (:func:`~lightning_app.commands._quiet.quiet_lightning`).
    Warnings Lightning raises at warning level and above still show.
    """
    import logging

    from lightning_app.commands._quiet import RANK_ZERO_LOGGERS, quiet_lightning

    loggers = [logging.getLogger(name) for name in (*RANK_ZERO_LOGGERS, "lightning.pytorch.accelerators.cuda")]
    levels = [logger.level for logger in loggers]
    for logger in loggers:
        logger.setLevel(logging.WARNING)
    try:
        with quiet_lightning(None):
            yield
    finally:
        for logger, level in zip(loggers, levels, strict=True):
            logger.setLevel(level)


def one_shot_note() -> str:
    """The sentence under the table on why OASIS-DC 1-shot can trail the training-free prior."""
    from lightning_app.recipe import recipe_trains_residual

    if recipe_trains_residual(1):
        return (
            "With one labelled frame OASIS-DC 1-shot can trail the prior: the refiner and the residual layer can "
            "overfit that frame's edges."
        )
    return (
        "With one labelled frame OASIS-DC 1-shot can trail the prior: the refiner can overfit that frame's edges, "
        "and the residual layer is not trained at 1 shot (RECIPE_TRAIN_RESIDUAL in lightning_app/recipe.py), so "
        "any gain over the prior there comes from the refiner alone."
    )


def _spread_table(runs: list[dict[str, dict]], reference: str = _PRIOR) -> tuple[str, dict[str, dict]]:
    """The Markdown table of several seeds' results (``mean ± std``) and the per-method summary for results.json."""

    def mean_std(values: list[float]) -> tuple[float, float]:
        return statistics.fmean(values), statistics.stdev(values)

    summary, lines = {}, []
    lines.append("| method | RMSE [m] | MAE [m] | RMSE / prior | time per frame [ms] |")
    lines.append("| --- | ---: | ---: | ---: | ---: |")
    for name in runs[0]:
        rows = [run[name] for run in runs]
        rmse, mae = [r["rmse_m"] for r in rows], [r["mae_m"] for r in rows]
        ratios = [
            run[name]["rmse_m"] / run[reference]["rmse_m"] for run in runs if run.get(reference, {}).get("rmse_m")
        ]
        (rm, rs), (mm, ms) = mean_std(rmse), mean_std(mae)
        seconds = statistics.median(r["seconds_per_frame"] for r in rows)
        ratio = f"{statistics.fmean(ratios):.2f} ± {statistics.stdev(ratios):.2f}" if len(ratios) > 1 else "-"
        lines.append(f"| {name} | {rm:.3f} ± {rs:.3f} | {mm:.3f} ± {ms:.3f} | {ratio} | {1e3 * seconds:.0f} |")
        summary[name] = {
            "rmse_m": rm,
            "mae_m": mm,
            "seconds_per_frame": seconds,
            "frames": sum(r["frames"] for r in rows),
            "rmse_m_std": rs,
            "mae_m_std": ms,
            "rmse_m_per_seed": rmse,
            "mae_m_per_seed": mae,
        }
    return "\n".join(lines) + "\n", summary


def _panel(array: np.ndarray, title: str) -> np.ndarray:
    """``array`` with ``title`` on a black box at its top left, the font shrunk to fit the width."""
    import cv2

    out = array.copy()
    scale = 0.45
    while scale > 0.3 and cv2.getTextSize(title, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0] > out.shape[1] - 8:
        scale -= 0.05
    (tw, th), _ = cv2.getTextSize(title, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    cv2.rectangle(out, (0, 0), (min(tw + 8, out.shape[1] - 1), th + 8), (0, 0, 0), -1)
    cv2.putText(out, title, (4, th + 4), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def _error_map(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """``|pred - gt|`` through inferno from 0 (black) to ``_ERROR_MAX_M`` m, grey where there is no ground truth."""
    import cv2
    import numpy as np

    from lightning_app.figures import MISSING_BGR

    valid = np.isfinite(gt) & (gt > 0)
    err = np.where(valid, np.abs(pred - gt), 0.0)
    color = cv2.applyColorMap(np.clip(err / _ERROR_MAX_M * 255, 0, 255).astype(np.uint8), cv2.COLORMAP_INFERNO)
    color[~valid] = MISSING_BGR
    return color


def _figure(
    item: dict, preds: dict[str, torch.Tensor], rmse: dict[str, float], d_max: float
) -> tuple[np.ndarray, list[str]]:
    """The demo figure (panels two by two, colour bars under the columns) and its panel titles, in reading order.

    Args:
        item: the held-out frame (``image``, ``sparse``, ``relative``, ``gt``).
        preds: ``(1, 1, H, W)`` depth by method: the prior, OASIS-DC 1-shot and 10-shot rows of the table.
        rmse: the RMSE in metres of each of ``preds`` on this frame, over its valid ground truth (missing: n/a).
        d_max: the far end of the depth colours.

    """
    import cv2
    import numpy as np

    from lightning_app.figures import colorbar_strip, colorize_depth, depth_strip

    gt = item["gt"][0].numpy()
    valid = np.isfinite(gt) & (gt > 0)
    d_min = float(gt[valid].min()) if valid.any() else 1.0
    depth_colours = {"d_max": d_max, "d_min": d_min, "colorbar": False}
    rgb = (item["image"].permute(1, 2, 0).numpy()[:, :, ::-1] * 255).round().astype(np.uint8)
    sparse = cv2.dilate(item["sparse"][0].numpy(), np.ones((2, 2), np.uint8))  # the points, 2 px wide
    rel = item["relative"][0].numpy()
    rel_c = cv2.applyColorMap((255 * (rel - rel.min()) / max(np.ptp(rel), 1e-9)).astype(np.uint8), cv2.COLORMAP_TURBO)
    names = [_PRIOR, "OASIS-DC 1-shot", "OASIS-DC 10-shot"]
    panels = [
        (rgb, "RGB"),
        (colorize_depth(sparse, **depth_colours), "sparse LiDAR (simulated)"),
        (rel_c, "monocular map (simulated, relative: no unit)"),
        (colorize_depth(gt, **depth_colours), "ground truth (simulated)"),
    ]
    short = {_PRIOR: "Poisson prior"}
    for name in names:
        title = f"{short.get(name, name)}: RMSE " + (f"{rmse[name]:.3f} m" if name in rmse else "n/a")
        panels.append((colorize_depth(preds[name][0, 0], **depth_colours), title))
    err = _error_map(preds[names[-1]][0, 0].numpy(), gt)
    panels.append((err, f"|error| of OASIS-DC 10-shot, 0-{_ERROR_MAX_M:.0f} m"))
    width = rgb.shape[1]
    depth_bar = depth_strip(
        width, d_min, d_max, " (sparse, ground truth, prior, OASIS-DC)", "no value / no ground truth"
    )
    error_ticks = [(k / _ERROR_MAX_M, f"{k}") for k in range(int(_ERROR_MAX_M) + 1)]
    error_bar = colorbar_strip(
        width,
        cv2.COLORMAP_INFERNO,
        error_ticks,
        [f"|error| [m] of OASIS-DC 10-shot, clipped at {_ERROR_MAX_M:.0f}", "|error| [m]"],
        missing="no ground truth",
    )
    tiles = [_panel(array, title) for array, title in panels]
    rows = [np.concatenate(tiles[i : i + 2], 1) for i in range(0, len(tiles), 2)]
    rows.append(np.concatenate([depth_bar, error_bar], 1))
    return np.concatenate(rows, 0), [title for _, title in panels]


def _finetune_and_score(seed: int, args, settings: dict, progress: _Progress) -> tuple[dict, dict, list]:
    """One seed's fine-tuning and scoring: ``(results, methods, per_frame)``, see ``evaluate_dataset``."""
    from lightning_app.evaluation import evaluate_dataset, method_table
    from lightning_app.recipe import finetune
    from oasis_modules.synthetic import SyntheticDepthCompletion

    h, w = settings["size"]
    train_args = {"kind": "street", "height": h, "width": w, "size": settings["n_train"], "seed": seed}
    test_set = SyntheticDepthCompletion("street", "test", settings["n_test"], height=h, width=w, seed=seed)
    where = args.out / "work" / (f"seed{seed}" if len(settings["seeds"]) > 1 else "")
    models = {}
    for shots in (1, 10):
        steps = settings["steps"][shots]
        progress.phase(f"seed {seed}: fine-tuning OASIS-DC on {shots} frame(s), {steps} steps ...")
        with _StepCounter(steps, progress.line).counting(), _quiet_trainer():
            model, seconds = finetune(
                shots, train_args, seed, where / f"{shots}shot", steps=steps, crop=settings["crop"]
            )
        models[f"OASIS-DC {shots}-shot"] = model
        progress.line(f"    fine-tuned OASIS-DC on {shots} frame(s): {steps} steps in {seconds:.0f} s")
    methods = method_table(settings["d_max"], "disparity", models)
    progress.phase(f"seed {seed}: scoring {len(methods)} methods on {len(test_set)} held-out frames ...")
    per_frame: list[dict] = []
    results = evaluate_dataset(test_set, methods, per_frame=per_frame)
    return results, methods, per_frame


def _parser() -> CommandParser:
    """The parser of ``oasis-dc demo``, with every option and its help."""
    parser = CommandParser(
        prog="oasis-dc demo",
        description=__doc__.splitlines()[0].replace("``", ""),
        formatter_class=DefaultsHelpFormatter,
    )
    parser.add_argument("--out", type=Path, default=Path("outputs/demo"), help="output folder (created)")
    seeding = parser.add_mutually_exclusive_group()
    seeding.add_argument(
        "--seed", type=int, default=None, help="seeds the scenes, the subsets and the training (default 0)"
    )
    seeding.add_argument(
        "--seeds",
        type=int,
        nargs="+",
        default=None,
        help="several seeds, one whole run each (its own scenes): the table gives mean ± std over them "
        "(the time grows with their number)",
    )
    parser.add_argument(
        "--fast",
        action="store_true",
        help=f"small scenes and short training, for CI: {_FAST_TIME}; the full demo takes minutes (README)",
    )
    return parser


def _make_out(parser: CommandParser, args: argparse.Namespace) -> None:
    """Create ``--out`` now, not after minutes of training; a folder that cannot be made is a usage error."""
    check_output_path("--out", args.out, "a folder for the table and the figure (created)", folder=True)
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        parser.error(f"--out: cannot create the folder {str(args.out)!r} ({err.strerror or err})")


def _settings(args: argparse.Namespace) -> dict:
    """The run's seeds, scene size, training steps and crop, and frame counts: ``--fast``'s, or the full demo's."""
    from lightning_app.recipe import recipe_steps

    seeds = list(dict.fromkeys(args.seeds)) if args.seeds else [0 if args.seed is None else args.seed]
    if args.fast:
        size, steps, crop, n_train, n_test = (48, 160), {1: 10, 10: 20}, (32, 64), 12, 2
    else:
        size, steps, crop, n_train, n_test = (176, 608), {1: recipe_steps(1), 10: recipe_steps(10)}, (96, 192), 20, 6
    return {
        "size": size,
        "steps": steps,
        "crop": crop,
        "n_train": n_train,
        "n_test": n_test,
        "d_max": 80.0,
        "seeds": seeds,
    }


def _announce(progress: _Progress, settings: dict) -> None:
    """The first line: the scenes, the seeds and the number of phases."""
    (h, w), seeds = settings["size"], settings["seeds"]
    which = f"seed {seeds[0]}" if len(seeds) == 1 else f"seeds {', '.join(map(str, seeds))}"
    progress.line(
        f"oasis-dc demo: generated street scenes {h}x{w}: {settings['n_train']} training, {settings['n_test']} "
        f"held-out frames (simulated), {which}; {progress.phases} phases"
    )


def _solve_one_frame(settings: dict, progress: _Progress) -> tuple[dict, dict]:
    """Phase 1: the Poisson prior on the first held-out frame, its time and the solver's own convergence report.

    The solver states its convergence itself (:class:`~oasis_modules.PoissonInfo`): the iterations it took and the
    relative residual of the solution it returns, recomputed after the iterations. Returns the frame and its batch
    of one, which the figure shows.
    """
    import torch

    from oasis_modules import PoissonPrior, poisson_prior
    from oasis_modules.synthetic import SyntheticDepthCompletion

    h, w = settings["size"]
    test_set = SyntheticDepthCompletion(
        "street", "test", settings["n_test"], height=h, width=w, seed=settings["seeds"][0]
    )
    item = test_set[0]
    batch = {k: v.unsqueeze(0) for k, v in item.items() if isinstance(v, torch.Tensor)}
    prior_module = PoissonPrior(space="disparity", d_max=settings["d_max"])
    t0 = time.perf_counter()
    _, aligned = prior_module(batch["relative"], batch["sparse"], return_aligned=True)
    t_prior = time.perf_counter() - t0
    tol = prior_module.tol
    _, info = poisson_prior(aligned, batch["sparse"], tol=tol, return_info=True)  # the same solve, before the clamp
    progress.phase(f"Poisson prior on a {h}x{w} frame: {1e3 * t_prior:.0f} ms, {int(info.iterations[0])} CG iterations")
    state = "converged" if bool(info.converged[0]) else "NOT converged"
    residual = float(info.residual[0])
    progress.line(f"    solver's own report: relative residual {residual:.1e} (tolerance {tol:g}), {state}")
    return item, batch


def _tables(runs: list[dict], settings: dict) -> tuple[str, dict, str, str]:
    """The held-out table, the summary for results.json, how the seeds spread, and the text of ``table.md``."""
    (h, w), seeds = settings["size"], settings["seeds"]
    frames = f"{settings['n_test']} held-out generated street frames ({h}x{w})"
    if len(seeds) == 1:
        from lightning_app.evaluation import format_table

        table, summary = format_table(runs[0]), runs[0]
        spread = f"seed {seeds[0]}, one seed: no spread (--seeds gives mean ± std)"
    else:
        table, summary = _spread_table(runs)
        summary = {name: {**row, "seeds": seeds} for name, row in summary.items()}
        spread = f"mean ± sample std over seeds {', '.join(map(str, seeds))}, each with its own scenes"
    text = (
        f"oasis-dc demo: {frames}, simulated LiDAR and monocular map; errors per image over valid ground truth, "
        f"averaged; {spread}. A simulation, not a benchmark on real data.\n\n{table}\n{one_shot_note()}\n"
    )
    return table, summary, spread, text


def _write_tables(out: Path, text: str, summary: dict) -> tuple[Path, Path]:
    """Write ``table.md`` and ``results.json`` to ``out``, each atomically; return their paths."""
    from lightning_app.writer import atomic_write

    md = atomic_write(out / "table.md", lambda f: f.write(text.encode()))
    js = atomic_write(out / "results.json", lambda f: f.write(json.dumps(summary, indent=2).encode()))
    return md, js


def _write_figure(out: Path, item: dict, batch: dict, first: tuple[dict, list], d_max: float) -> tuple[Path, list[str]]:
    """The figure of the first seed's first held-out frame (the one of phase 1): its file and its panel titles."""
    import torch

    from lightning_app.writer import write_png_atomic

    methods, per_frame = first
    names = (_PRIOR, "OASIS-DC 1-shot", "OASIS-DC 10-shot")
    with torch.no_grad():
        preds = {name: methods[name](batch) for name in names}
    rmse = next((row["rmse_m"] for row in per_frame if row["key"] == str(item["key"])), {})  # {}: frame not scored
    image, titles = _figure(item, preds, rmse, d_max)
    return write_png_atomic(out / "figure.png", image), titles


def main(argv: list[str] | None = None) -> int:
    """Run the demo: generate the scenes, fine-tune, score, write the table and the figure.

    Args:
        argv: the command's arguments, after ``demo``; ``None`` reads them from ``sys.argv``.

    Returns:
        0, the process exit status; a usage error exits with status 2 (:class:`CommandParser`).

    """
    parser = _parser()
    args = parser.parse_args(argv)
    _make_out(parser, args)
    settings = _settings(args)
    seeds = settings["seeds"]
    progress = _Progress(1 + 3 * len(seeds) + 1)
    _announce(progress, settings)
    item, batch = _solve_one_frame(settings, progress)
    runs, first = [], None
    for seed in seeds:
        results, methods, per_frame = _finetune_and_score(seed, args, settings, progress)
        runs.append(results)
        first = first or (methods, per_frame)
    table, summary, spread, text = _tables(runs, settings)
    progress.phase("writing the table and the figure ...")
    md, js = _write_tables(args.out, text, summary)
    fig, titles = _write_figure(args.out, item, batch, first, settings["d_max"])
    progress.line(f"\nheld-out errors, {spread}:\n")
    progress.line(table)
    progress.line(one_shot_note() + "\n")
    progress.line(f"wrote {md}, {js} and {fig}")
    progress.line(f"    figure, frame {item['key']} of seed {seeds[0]}: " + " | ".join(titles))
    progress.line(f"done in {progress.elapsed():.0f} s; outputs in {args.out.resolve()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
