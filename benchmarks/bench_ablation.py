"""The paper's ablation (residual on/off x scale alignment on/off) and shot sweep on generated scenes, one command.

For each seed: a pool of generated training frames (streets: KITTI-like, simulated 64-beam LiDAR; rooms: NYU-like,
500 random points) and ``--test`` held-out frames. Every variant of :class:`~oasis_modules.OASISDC` is fine-tuned
with the recipe of :func:`lightning_app.recipe.finetune` on the 1-, 10- and 100-shot subsets drawn with the seed
(model selection on the subset's held-out 30 % only, for 10 and 100 shots), then scored on the held-out frames
together with the training-free prior. The tables give, in the paper's layout, the mean ± standard deviation over
the seeds of the per-seed mean errors, and the relative change against the training-free Poisson prior (the mean of
the per-seed ratios).

The variants, the paper's two switches (``OASISDC(use_residual=..., use_scale=...)``):

* ``full`` (residual, scale): the method;
* ``scale`` (no residual): the head only guides the refiner;
* ``residual`` (no scale alignment): the prior follows the unaligned relative map;
* ``neither``.

Every finished run is stored in ``--results`` (JSON, rewritten atomically), so an interrupted sweep resumes where it
stopped and the tables can be printed again from it (``--report``). All of it is a simulation: the monocular map is
the surrogate of :mod:`oasis_modules.synthetic`.

Run: ``python benchmarks/bench_ablation.py --kind street`` (3 seeds, every variant and shot), ``--kind indoor``;
``--variants full --shots 1 10`` for a part; ``--quick`` for a smoke run on tiny scenes. The recipe experiments of
``docs/results/index.md`` override it: ``--steps``, ``--residual-gain``, ``--train-residual yes|no``, ``--guidance
encoder|decoder`` (the refiner's features, ``docs/model.md``; write those runs to
their own ``--results`` file: the store is keyed by kind, seed, variant and shots only; each run records its steps,
residual gain, pool size and whether the residual was trained).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import sys
import tempfile
import time

import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lightning_app.evaluation import CLASSICAL_METHODS, evaluate_dataset, method_table  # noqa: E402
from lightning_app.recipe import finetune, recipe_steps  # noqa: E402
from lightning_app.writer import atomic_write  # noqa: E402
from oasis_modules import OASISDC, ResidualHead  # noqa: E402
from oasis_modules.synthetic import SYNTHETIC_D_MAX, SyntheticDepthCompletion  # noqa: E402

VARIANTS = {"neither": (False, False), "residual": (True, False), "scale": (False, True), "full": (True, True)}
PRIOR = "Poisson prior (training-free)"
CLASSICAL = (*CLASSICAL_METHODS, "aligned monocular map")
SIZES = {"street": (176, 608), "indoor": (240, 320)}
CROPS = {"street": (96, 192), "indoor": (96, 128)}


def _key(kind: str, seed: int, variant: str, shots: int) -> str:
    return f"{kind}/seed{seed}/{variant}/{shots}"


def _load(path: pathlib.Path) -> dict:
    return json.loads(path.read_text()) if path.exists() else {}


def _save(path: pathlib.Path, results: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda f: f.write(json.dumps(results, indent=1, sort_keys=True).encode()))


def _mean_sd(values: list[float]) -> str:
    if not values:
        return "n/a"
    sd = f" ± {statistics.stdev(values):.3f}" if len(values) > 1 else ""
    return f"{statistics.fmean(values):.3f}{sd}"


def _ratio(values: list[float]) -> str:
    return f"{statistics.fmean(values):.3f}x" if values else "n/a"


def _runs(results: dict, kind: str, seeds: list[int], variant: str, shots: int) -> list[tuple[dict, dict]]:
    """``(run, prior)`` pairs of the seeds that have both."""
    keys = [(_key(kind, d, variant, shots), _key(kind, d, "prior", 0)) for d in seeds]
    return [(results[k], results[p]) for k, p in keys if k in results and p in results]


def report(results: dict, kind: str, seeds: list[int], shots: list[int]) -> str:
    """The ablation table (mean ± std over seeds, metres) and the relative-change table, in Markdown."""
    head = "| Residual | Scale | " + " | ".join(f"{s}-shot RMSE | {s}-shot MAE" for s in shots) + " |"
    rule = "| :-: | :-: |" + " ---: | ---: |" * len(shots)
    lines = [f"### {kind}: RMSE / MAE [m], mean ± std over seeds {seeds}", "", head, rule]
    priors = [p for _, p in _runs(results, kind, seeds, "prior", 0)]
    prior_cells = f"{_mean_sd([p['rmse_m'] for p in priors])} | {_mean_sd([p['mae_m'] for p in priors])}"
    lines.append("| training-free prior | | " + " | ".join([prior_cells] * len(shots)) + " |")
    ratios = [
        "",
        f"### {kind}: against the training-free prior (mean of per-seed ratios; < 1 is better)",
        "",
        head,
        rule,
    ]
    for variant, (res, scale) in VARIANTS.items():
        cells, rcells = [], []
        for s in shots:
            runs = _runs(results, kind, seeds, variant, s)
            few = f" ({len(runs)} seed{'s' if len(runs) > 1 else ''})" if 0 < len(runs) < len(seeds) else ""
            cells.append(f"{_mean_sd([r['rmse_m'] for r, _ in runs])}{few} | {_mean_sd([r['mae_m'] for r, _ in runs])}")
            rmse = _ratio([r["rmse_m"] / p["rmse_m"] for r, p in runs])
            rcells.append(f"{rmse}{few} | {_ratio([r['mae_m'] / p['mae_m'] for r, p in runs])}")
        flags = f"| {'✓' if res else ''} | {'✓' if scale else ''} |"
        lines.append(f"{flags} " + " | ".join(cells) + " |")
        ratios.append(f"{flags} " + " | ".join(rcells) + " |")
    free = ["", f"### {kind}: training-free methods (mean ± std over seeds {seeds})", ""]
    free += ["| method | RMSE [m] | MAE [m] | RMSE / prior | MAE / prior |", "| --- | ---: | ---: | ---: | ---: |"]
    for name in (*CLASSICAL, "prior"):
        runs = _runs(results, kind, seeds, name, 0)
        if runs:
            rmse, mae = [r["rmse_m"] for r, _ in runs], [r["mae_m"] for r, _ in runs]
            free.append(f"| {PRIOR if name == 'prior' else name} | {_mean_sd(rmse)} | {_mean_sd(mae)} | "
                        f"{_ratio([r['rmse_m'] / p['rmse_m'] for r, p in runs])} | "
                        f"{_ratio([r['mae_m'] / p['mae_m'] for r, p in runs])} |")  # fmt: skip
    return "\n".join(lines + ratios + free)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kind", choices=tuple(SIZES), default="street")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--shots", type=int, nargs="+", default=[1, 10, 100])
    parser.add_argument("--variants", nargs="+", choices=tuple(VARIANTS), default=list(VARIANTS))
    parser.add_argument("--test", type=int, default=6, help="held-out frames per seed")
    parser.add_argument(
        "--pool", type=int, default=150, help="generated training frames per seed the subsets are drawn from"
    )
    parser.add_argument("--steps", type=int, default=None, help="override the recipe's step budget (an experiment)")
    parser.add_argument("--residual-gain", type=float, default=None, help="override ResidualHead's residual_gain")
    parser.add_argument(
        "--guidance", choices=("encoder", "decoder"), default=None, help="override ResidualHead's guidance features"
    )
    parser.add_argument(
        "--train-residual",
        choices=("recipe", "yes", "no"),
        default="recipe",
        help="train the residual layer as the recipe says (not with one frame), always, or never",
    )
    parser.add_argument(
        "--results",
        type=pathlib.Path,
        nargs="+",
        default=[ROOT / "outputs" / "bench_ablation.json"],
        help="JSON store: runs are written to the first file; all are read (to merge parallel sweeps)",
    )
    parser.add_argument("--report", action="store_true", help="only print the tables from --results")
    parser.add_argument("--no-train", action="store_true", help="only score the training-free methods")
    parser.add_argument("--quick", action="store_true", help="tiny scenes and a few steps (a smoke run)")
    args = parser.parse_args()
    if args.quick:
        args.results = [args.results[0].with_name("bench_ablation_quick.json")]
    results: dict = {}
    for path in args.results[::-1]:  # the first file wins
        results.update(_load(path))
    if not args.report:
        run(args, results)
    print(report(results, args.kind, args.seeds, args.shots))


def run(args: argparse.Namespace, results: dict) -> None:
    h, w = (48, 96) if args.quick else SIZES[args.kind]
    crop = (32, 48) if args.quick else CROPS[args.kind]
    d_max = SYNTHETIC_D_MAX[args.kind]
    print(f"# bench_ablation: {args.kind} {h}x{w}, torch {torch.__version__}, {torch.get_num_threads()} threads, CPU")
    work = pathlib.Path(tempfile.mkdtemp(prefix="bench_ablation_"))
    for seed in args.seeds:
        test = SyntheticDepthCompletion(args.kind, "test", 2 if args.quick else args.test, height=h, width=w, seed=seed)
        pool = {"kind": args.kind, "height": h, "width": w, "size": max(args.pool, 20), "seed": seed}
        key = _key(args.kind, seed, "prior", 0)
        if key not in results or _key(args.kind, seed, CLASSICAL[0], 0) not in results:
            scores = evaluate_dataset(test, method_table(d_max, "disparity"))
            results[key] = scores[PRIOR]
            for name in CLASSICAL:
                results[_key(args.kind, seed, name, 0)] = scores[name]
            _save(args.results[0], results)
        for variant in [] if args.no_train else args.variants:
            use_residual, use_scale = VARIANTS[variant]
            for shots in args.shots:
                key = _key(args.kind, seed, variant, shots)
                if key in results:
                    continue
                head_args = {"residual_gain": args.residual_gain, "guidance": args.guidance}
                head_args = {k: v for k, v in head_args.items() if v is not None}
                head = ResidualHead(3, d_max=d_max, **head_args) if head_args else None
                model = OASISDC(head=head, d_max=d_max, use_residual=use_residual, use_scale=use_scale)
                steps = 10 if args.quick else args.steps or recipe_steps(shots)
                module_args = {}
                if args.train_residual != "recipe":
                    module_args["train_residual"] = args.train_residual == "yes"
                model, seconds = finetune(
                    shots, pool, seed, work / key, steps=steps, crop=crop, model=model, module_args=module_args
                )
                t0 = time.perf_counter()
                score = evaluate_dataset(
                    test, {variant: lambda b, m=model: m(b["image"], b["sparse"], b["relative"]).depth}
                )
                recipe = {"steps": steps, "residual_gain": model.head.residual_gain, "pool": pool["size"],
                          "guidance": model.head.guidance}  # fmt: skip
                recipe["train_residual"] = bool(model.head.residual.weight.requires_grad)
                results[key] = {**score[variant], "fit_seconds": seconds, **recipe}
                _save(args.results[0], results)
                prior = results[_key(args.kind, seed, "prior", 0)]
                print(f"{key}: {steps} steps in {seconds:.0f} s; RMSE {score[variant]['rmse_m']:.3f} m "
                      f"({score[variant]['rmse_m'] / prior['rmse_m']:.3f}x prior), MAE {score[variant]['mae_m']:.3f} m "
                      f"({score[variant]['mae_m'] / prior['mae_m']:.3f}x); scored in {time.perf_counter() - t0:.0f} s",
                      flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
