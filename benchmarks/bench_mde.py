"""Speed and memory of Depth Anything V2 (``oasis_modules.mde``) per encoder, dtype and image size.

Each configuration runs in a fresh subprocess, so that its peak resident memory (CPU) or peak allocated memory
(CUDA) is its own. The model has random weights: its cost is that of the real checkpoint (same shapes, same
operations). A timing is the median and the minimum of ``--repeats`` calls of ``model.infer`` (official
preprocessing at ``input_size=518``, network, bilinear resize back) after one warm-up call, under
``torch.no_grad()``; on a shared machine the minimum is the better estimate of the cost.

    python benchmarks/bench_mde.py                         # vits, vitb, vitl at 518x518 and 375x1242, fp32 + bf16
    python benchmarks/bench_mde.py --encoders vitg --sizes 518x518 --dtypes float32
    python benchmarks/bench_mde.py --device cuda --encoders vits vitb vitl vitg

The GFLOP column counts the floating-point operations of one network pass (``torch.utils.flop_counter`` on the meta
device, 2 per multiply-add): unlike the timings it does not depend on the machine or its load. The reference,
measured in the same process right after the timed calls, is the throughput of a 2048 x 2048 matrix product in the
same dtype; the ratio (achieved GFLOP/s over it) says how well the model uses the machine, and is less sensitive to
other jobs on a shared machine than the seconds. Prints a Markdown table; ``--json FILE`` also writes the rows.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from oasis_modules.mde import DepthAnythingV2, depth_anything_input_size  # noqa: E402

DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


def _random_model(encoder: str, dtype: torch.dtype, device: str) -> DepthAnythingV2:
    """Random weights without the slow truncated-normal initialisation: built on meta, then filled in place."""
    with torch.device("meta"):
        model = DepthAnythingV2(encoder).to(dtype)  # the dtype is set before any memory is taken
    model = model.to_empty(device=device)
    g = torch.Generator(device=device).manual_seed(0)
    with torch.no_grad():
        for p in model.parameters():
            std = 1.0 / math.sqrt(p[0].numel()) if p.ndim >= 2 else 0.02
            p.normal_(0.0, std, generator=g)
    return model.eval().requires_grad_(False)


def _gflop(encoder: str, height: int, width: int) -> float:
    """Floating-point operations of one network pass (2 per multiply-add), counted on the meta device: free."""
    with torch.device("meta"):
        model = DepthAnythingV2(encoder).eval()
    x = torch.empty(1, 3, *depth_anything_input_size(height, width), device="meta")
    with FlopCounterMode(display=False) as counter, torch.no_grad():
        model(x)
    return counter.get_total_flops() / 1e9


def _matmul_gflops(dtype: torch.dtype, device: str, sync, n: int = 2048, repeats: int = 5) -> float:
    """The reference: GFLOP/s of an ``n x n`` matrix product in ``dtype``, measured in the same process and minute."""
    a = torch.randn(n, n, device=device).to(dtype)
    b = torch.randn(n, n, device=device).to(dtype)
    times = []
    for i in range(repeats + 1):
        sync()
        t = time.perf_counter()
        a @ b
        sync()
        if i:
            times.append(time.perf_counter() - t)
    return 2 * n**3 / min(times) / 1e9


def _child(encoder: str, dtype_name: str, height: int, width: int, repeats: int, device: str) -> dict:
    torch.manual_seed(0)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t0 = time.perf_counter()
    model = _random_model(encoder, DTYPES[dtype_name], device)
    build_s = time.perf_counter() - t0
    n_params = sum(p.numel() for p in model.parameters())
    weight_mb = sum(p.numel() * p.element_size() for p in model.parameters()) / 2**20
    images = torch.rand(1, 3, height, width, device=device)
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    times = []
    with torch.no_grad():
        for i in range(repeats + 1):
            sync()
            t = time.perf_counter()
            value = model.infer(images).value
            sync()
            if i:  # the first call is a warm-up
                times.append(time.perf_counter() - t)
    assert value.shape == (1, 1, height, width) and bool(torch.isfinite(value).all())
    reference = _matmul_gflops(DTYPES[dtype_name], device, sync)
    gflop = _gflop(encoder, height, width)
    row = {
        "encoder": encoder,
        "dtype": dtype_name,
        "image": f"{height}x{width}",
        "network_input": "x".join(map(str, depth_anything_input_size(height, width))),
        "params_M": round(n_params / 1e6, 1),
        "weights_MiB": round(weight_mb),
        "median_s": round(statistics.median(times), 3),
        "min_s": round(min(times), 3),
        "repeats": repeats,
        "build_s": round(build_s, 1),
        "gflop": round(gflop),
        "gflop_per_s": round(gflop / min(times), 1),
        "matmul_gflop_per_s": round(reference, 1),
        "of_matmul": round(gflop / min(times) / reference, 3),
    }
    if device.startswith("cuda"):
        row["peak_MiB"] = round(torch.cuda.max_memory_allocated() / 2**20)
    else:
        row["peak_rss_MiB"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
        row["start_rss_MiB"] = round(rss0)
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--encoders", nargs="+", default=["vits", "vitb", "vitl"])
    parser.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"], choices=sorted(DTYPES))
    parser.add_argument("--sizes", nargs="+", default=["518x518", "375x1242"], help="image sizes HxW")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--json", type=Path, help="also write the rows as JSON")
    parser.add_argument("--child", nargs=4, metavar=("ENCODER", "DTYPE", "H", "W"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.child:
        enc, dt, h, w = args.child
        print(json.dumps(_child(enc, dt, int(h), int(w), args.repeats, args.device)))
        return 0
    device_name = torch.cuda.get_device_name() if args.device.startswith("cuda") else platform.processor() or "cpu"
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    print(f"# Depth Anything V2 on {args.device} ({device_name}), torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads, load average {load}; median of {args.repeats} infer call(s) "
          "after a warm-up\n")  # fmt: skip
    mem = "peak MiB (CUDA allocated)" if args.device.startswith("cuda") else "peak RSS MiB (process)"
    head = "| encoder | dtype | image | network input | params (M) | GFLOP | weights MiB | s / image, median | min |"
    print(f"{head} GFLOP/s | matmul GFLOP/s (reference) | ratio | {mem} |")
    print("| --- | --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    rows = []
    for enc in args.encoders:
        for dt in args.dtypes:
            for size in args.sizes:
                h, w = size.lower().split("x")
                cmd = [sys.executable, __file__, "--child", enc, dt, h, w, "--repeats", str(args.repeats)]
                cmd += ["--device", args.device] + (["--threads", str(args.threads)] if args.threads else [])
                proc = subprocess.run(cmd, capture_output=True, text=True)
                if proc.returncode:
                    print(f"| {enc} | {dt} | {size} | failed: {proc.stderr.strip().splitlines()[-1]} ||||||||||")
                    continue
                row = json.loads(proc.stdout.strip().splitlines()[-1])
                rows.append(row)
                peak = row.get("peak_MiB", row.get("peak_rss_MiB"))
                print(
                    f"| {enc} | {dt} | {row['image']} | {row['network_input']} | {row['params_M']} | {row['gflop']} | "
                    f"{row['weights_MiB']} | {row['median_s']} | {row['min_s']} | {row['gflop_per_s']} | "
                    f"{row['matmul_gflop_per_s']} | {row['of_matmul']} | {peak} |",
                    flush=True,
                )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
