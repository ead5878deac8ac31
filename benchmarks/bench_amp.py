"""The accuracy cost (and the speed) of running the head and the refiner in bfloat16 / float16 (``OASISDC(amp_dtype)``).

A model fine-tuned with the recipe (``lightning_app.recipe.finetune``, generated streets, ``--shots`` frames, seed 0;
a random-weight model would say nothing about accuracy) is scored on ``--test`` held-out frames in float32 and under
each low-precision dtype: RMSE and MAE against the ground truth, the ratio to float32's, and the largest and the mean
absolute change of the output against float32's. The prior runs in float32 in every mode (its output is identical).
Times: the median forward per frame on this device (synchronised on a GPU), in the same process.

Run: ``python benchmarks/bench_amp.py`` (about 3 minutes on one CPU core; ``--device cuda`` on a GPU, where float16
and bfloat16 convolutions are fast; on a CPU without AMX they are emulated and slower, so the CPU times show only
that the path runs).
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

from lightning_app.recipe import finetune  # noqa: E402
from oasis_modules.metrics import valid_depth_mask  # noqa: E402
from oasis_modules.synthetic import SYNTHETIC_D_MAX, SyntheticDepthCompletion  # noqa: E402

DTYPES = {"float32": None, "bfloat16": torch.bfloat16, "float16": torch.float16}


def _median_ms(fn, device: torch.device, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--shots", type=int, default=1)
    parser.add_argument("--test", type=int, default=6)
    parser.add_argument("--size", default="176x608", help="HxW of the generated frames")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    device = torch.device(args.device)
    h, w = (int(v) for v in args.size.split("x"))
    d_max = SYNTHETIC_D_MAX["street"]
    pool = {"kind": "street", "height": h, "width": w, "size": 20, "seed": 0}
    with tempfile.TemporaryDirectory() as work:
        model, seconds = finetune(args.shots, pool, 0, pathlib.Path(work))
    model = model.to(device).eval()
    test = SyntheticDepthCompletion("street", "test", args.test, height=h, width=w, seed=0)
    frames = [
        {k: v.unsqueeze(0).to(device) for k, v in test[i].items() if torch.is_tensor(v)} for i in range(len(test))
    ]
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {torch.get_num_threads()} thread(s)"
    print(f"# bench_amp: {args.shots}-shot model ({seconds:.0f} s fit), {len(frames)} street frames {h}x{w}, {name}")
    outputs, rows = {}, []
    for label, dtype in DTYPES.items():
        model.amp_dtype = dtype
        preds, sq, ab, n = [], 0.0, 0.0, 0
        with torch.no_grad():
            for f in frames:
                out = model(f["image"], f["sparse"], f["relative"])
                preds.append(out.depth.float())
                valid = valid_depth_mask(f["gt"])
                err = (out.depth.double() - f["gt"].double())[valid]
                sq, ab, n = sq + float(err.square().sum()), ab + float(err.abs().sum()), n + int(valid.sum())
            f = frames[0]
            ms = _median_ms(lambda f=f: model(f["image"], f["sparse"], f["relative"]), device, args.repeats)
        outputs[label] = preds
        rows.append((label, (sq / n) ** 0.5, ab / n, ms))
    model.amp_dtype = None
    base = rows[0]
    print("\n| head + refiner in | RMSE [m] | MAE [m] | RMSE / float32 | MAE / float32 | max abs change [m] "
          "| mean abs change [m] | forward ms per frame | time / float32 |")  # fmt: skip
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for label, rmse, mae, ms in rows:
        diffs = [(a - b).abs() for a, b in zip(outputs[label], outputs["float32"], strict=True)]
        print(f"| {label} | {rmse:.4f} | {mae:.4f} | {rmse / base[1]:.4f} | {mae / base[2]:.4f} "
              f"| {max(float(d.max()) for d in diffs):.4f} | {statistics.fmean(float(d.mean()) for d in diffs):.5f} "
              f"| {ms:.1f} | {ms / base[3]:.2f} |")  # fmt: skip
    print(f"\nd_max {d_max} m; the prior ran in float32 in every row.")


if __name__ == "__main__":
    main()
