"""Completion accuracy and speed of every method on generated street scenes (several seeds).

For each seed, 20 training and ``--test`` held-out street scenes (176x608 by default, simulated LiDAR and monocular
map); OASIS-DC is fine-tuned on 1 and on 10 of the training frames with the recipe of
:func:`lightning_app.recipe.finetune` (100 / 300 steps on 96x192 crops, as in the demo); every method is scored on
the held-out frames. The table gives the mean and the standard deviation over the seeds of the per-seed mean errors,
and the median time per frame. The real samples have their own script, ``benchmarks/bench_real_samples.py``, and the
ablation and the 100-shot regime ``benchmarks/bench_ablation.py``.

Run: ``python benchmarks/bench_completion.py`` (about 15 minutes on a quiet 2-core CPU); ``--quick`` for one seed
and tiny scenes. It prints a Markdown table (paste it into docs/results/index.md).
"""

from __future__ import annotations

import argparse
import pathlib
import statistics
import sys
import tempfile
import time

import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from lightning_app.evaluation import evaluate_dataset, method_table  # noqa: E402
from lightning_app.recipe import finetune  # noqa: E402
from oasis_modules.synthetic import SyntheticDepthCompletion  # noqa: E402


def sd(v: list[float]) -> float:
    return statistics.stdev(v) if len(v) > 1 else 0.0


def _table(rows: dict[str, list[dict]], time_key: str = "seconds_per_frame") -> str:
    lines = ["| method | RMSE [m] | MAE [m] | time per frame [ms] |", "| --- | ---: | ---: | ---: |"]
    for name, runs in rows.items():
        rmse = [r["rmse_m"] for r in runs]
        mae = [r["mae_m"] for r in runs]
        t = statistics.median(r[time_key] for r in runs)
        lines.append(
            f"| {name} | {statistics.fmean(rmse):.3f} ± {sd(rmse):.3f} | {statistics.fmean(mae):.3f} ± {sd(mae):.3f} "
            f"| {1e3 * t:.0f} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--test", type=int, default=6, help="held-out frames per seed")
    parser.add_argument("--quick", action="store_true", help="one seed, tiny scenes, short training")
    args = parser.parse_args()
    if args.quick:
        args.seeds, size, steps, crop, args.test = [0], (64, 224), {1: 10, 10: 20}, (32, 64), 2
    else:
        size, steps, crop = (176, 608), {1: 100, 10: 300}, (96, 192)
    h, w = size
    print(f"# bench_completion: torch {torch.__version__}, {torch.get_num_threads()} threads, CPU, {h}x{w} streets")
    rows: dict[str, list[dict]] = {}
    work = pathlib.Path(tempfile.mkdtemp(prefix="bench_completion_"))
    for seed in args.seeds:
        models, fit_time = {}, {}
        for shots in (1, 10):
            train = {"kind": "street", "height": h, "width": w, "size": 20, "seed": seed}
            run_dir = work / f"seed{seed}" / str(shots)
            model, seconds = finetune(shots, train, seed, run_dir, steps=steps[shots], crop=crop)
            models[f"OASIS-DC {shots}-shot"] = model
            fit_time[shots] = seconds
        test = SyntheticDepthCompletion("street", "test", args.test, height=h, width=w, seed=seed)
        t0 = time.perf_counter()
        results = evaluate_dataset(test, method_table(80.0, "disparity", models))
        print(f"seed {seed}: fine-tuning {fit_time[1]:.0f} s (1-shot), {fit_time[10]:.0f} s (10-shot); "
              f"evaluation {time.perf_counter() - t0:.0f} s")  # fmt: skip
        for name, r in results.items():
            rows.setdefault(name, []).append(r)
    print(f"\n## Synthetic streets: {len(args.seeds)} seeds x {args.test} held-out frames (mean ± std over seeds)\n")
    print(_table(rows))


if __name__ == "__main__":
    main()
