"""``oasis-dc demo``: the whole method on generated street scenes, in a few minutes on a CPU, without any download.

It generates training and held-out KITTI-like street scenes (ray-cast geometry, simulated 64-beam LiDAR with
parallax and noise, and a *simulated* monocular map calibrated to a zero-shot AbsRel of 0.08: no network weights are
used), then

1. checks the fast Poisson solver against an exact SciPy sparse solve on a held-out frame,
2. fine-tunes OASIS-DC on 1 and on 10 training frames,
3. scores every method on the held-out frames (nearest-neighbour, Laplace, morphological fill, the aligned monocular
   map, the training-free Poisson prior, OASIS-DC 1-shot and 10-shot),
4. writes the table (``table.md``, ``results.json``) and a figure (``figure.png``: RGB, sparse input, monocular map,
   prior, final depth, error) to the output folder, which it names at the end.

Everything here is a simulation: the numbers show that the machinery works, not how it does on real data.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np
import torch

__all__ = ["main"]


def _panel(array: np.ndarray, title: str) -> np.ndarray:
    out = array.copy()
    cv2.rectangle(out, (0, 0), (8 + 9 * len(title), 20), (0, 0, 0), -1)
    cv2.putText(out, title, (4, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def _figure(item: dict, prior: torch.Tensor, final: torch.Tensor, d_max: float) -> np.ndarray:
    from lightning_app.writer import colorize_depth

    rgb = (item["image"].permute(1, 2, 0).numpy()[:, :, ::-1] * 255).round().astype(np.uint8)
    sparse = colorize_depth(item["sparse"][0], d_max)
    sparse = cv2.dilate(sparse, np.ones((2, 2), np.uint8))
    rel = item["relative"][0].numpy()
    rel_c = cv2.applyColorMap((255 * (rel - rel.min()) / max(np.ptp(rel), 1e-9)).astype(np.uint8), cv2.COLORMAP_TURBO)
    gt = item["gt"][0].numpy()
    err = np.abs(final[0, 0].numpy() - gt) * (gt > 0)
    err_c = cv2.applyColorMap(np.clip(err / 5.0 * 255, 0, 255).astype(np.uint8), cv2.COLORMAP_INFERNO)
    err_c[gt <= 0] = 0
    panels = [
        _panel(rgb, "RGB"),
        _panel(sparse, "sparse LiDAR (simulated)"),
        _panel(rel_c, "monocular map (simulated)"),
        _panel(colorize_depth(prior[0, 0], d_max), "Poisson prior"),
        _panel(colorize_depth(final[0, 0], d_max), "OASIS-DC 10-shot"),
        _panel(err_c, "|error| 0-5 m"),
    ]
    return np.concatenate([np.concatenate(panels[i : i + 2], 1) for i in range(0, 6, 2)], 0)


def main(argv: list[str] | None = None) -> int:
    """Run the demo; returns the process exit code."""
    parser = argparse.ArgumentParser(prog="oasis-dc demo", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("outputs/demo"), help="output folder")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--fast", action="store_true", help="small scenes and short training, for CI (about 1 min)")
    args = parser.parse_args(argv)
    from lightning_app.evaluate import evaluate_dataset, format_table, method_table, write_results
    from lightning_app.recipe import finetune, recipe_steps
    from lightning_app.writer import write_png_atomic
    from oasis_modules import PoissonPrior, poisson_prior
    from oasis_modules.synthetic import SyntheticDepthCompletion

    t_start = time.perf_counter()
    if args.fast:
        size, steps, crop, n_train, n_test = (48, 160), {1: 10, 10: 20}, (32, 64), 12, 2
    else:
        size, steps, crop, n_train, n_test = (176, 608), {1: recipe_steps(1), 10: recipe_steps(10)}, (96, 192), 20, 6
    h, w = size
    d_max = 80.0
    train_args = {"kind": "street", "height": h, "width": w, "size": n_train, "seed": args.seed}
    test_set = SyntheticDepthCompletion("street", "test", n_test, height=h, width=w, seed=args.seed)
    print(f"oasis-dc demo: generated street scenes {h}x{w}: {n_train} training, {n_test} held-out frames (simulated)")

    item = test_set[0]
    batch = {k: v.unsqueeze(0) for k, v in item.items() if isinstance(v, torch.Tensor)}
    prior_module = PoissonPrior(space="disparity", d_max=d_max)
    t0 = time.perf_counter()
    prior, aligned = prior_module(batch["relative"], batch["sparse"], return_aligned=True)
    t_prior = time.perf_counter() - t0
    _, info = poisson_prior(aligned, batch["sparse"], return_info=True)
    print(f"1. Poisson prior on a {h}x{w} frame: {1e3 * t_prior:.0f} ms, {int(info.iterations[0])} CG iterations")
    try:
        from oasis_modules.reference import poisson_prior_scipy

        exact = torch.from_numpy(poisson_prior_scipy(aligned, batch["sparse"])).float()
        print(f"   fast solver vs exact SciPy solve: max |diff| = {1e3 * (prior - exact).abs().max().item():.3f} mm")
    except ImportError:  # scipy is a dev extra
        print("   (SciPy not installed: exact-solve check skipped)")

    models = {}
    for shots in (1, 10):
        workdir = args.out / "work" / f"{shots}shot"
        model, seconds = finetune(shots, train_args, args.seed, workdir, steps=steps[shots], crop=crop)
        models[f"OASIS-DC {shots}-shot"] = model
        print(f"2. fine-tuned OASIS-DC on {shots} frame(s): {steps[shots]} steps in {seconds:.0f} s")

    results = evaluate_dataset(test_set, method_table(d_max, "disparity", models))
    header = (
        f"oasis-dc demo: {n_test} held-out generated street frames ({h}x{w}), simulated LiDAR and monocular map; "
        "errors per image over valid ground truth, averaged. A simulation, not a benchmark on real data.\n\n"
    )
    md, js = write_results(args.out, results, header)
    print("3. held-out errors:\n")
    print(format_table(results))
    with torch.no_grad():
        final = models["OASIS-DC 10-shot"](batch["image"], batch["sparse"], batch["relative"]).depth
    fig = write_png_atomic(args.out / "figure.png", _figure(item, prior, final, d_max))
    print(f"4. wrote {md}, {js} and {fig}")
    print(f"done in {time.perf_counter() - t_start:.0f} s; outputs in {args.out.resolve()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
