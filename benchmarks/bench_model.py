"""Speed and memory of the OASIS-DC model, stage by stage, against a CSPN-style propagation measured in the same run.

For each image size and batch size it reports, for the default ``OASISDC()`` (KITTI configuration: d_max 80 m, kernels
3/5/7, 6 iterations, embed_dim 8):

* the learnable parameters (the Poisson prior has none);
* the forward time of each stage, run on its own with its inputs precomputed (``prior``: alignment + Poisson solve;
  ``head``: the residual head; ``refiner``: the hyperbolic affinity refiner), and of the whole model;
* the forward + backward time of one training step (model forward, loss, backward to every parameter; the prior's
  inputs do not require gradients, as with a frozen monocular model);
* the operations each stage of the inference forward dispatches, counted with a ``TorchDispatchMode`` (all ATen
  calls, and those that are not views or bare allocations): on a GPU each of the latter is at least one kernel
  launch, so this count, not the arithmetic, bounds a small frame's latency there;
* the peak memory of the forward (inference) and of the training step: on the GPU ``torch.cuda.max_memory_allocated``;
  on the CPU the growth of the process's peak resident set over its size before the first run (each configuration
  runs in its own process, so the numbers do not mix);
* the reference, in the same process on the same features: a plain CSPN-style refiner with the same kernel sizes and
  iterations (:class:`CSPNRefiner` below: affinities from a 3x3 convolution, normalised by the sum of their absolute
  values, centre weight ``1 - sum``, the CSPN recurrence with the initial depth at the centre, per-pixel softmax gates
  across the kernels as in CSPN++, the sparse depth replacing the estimate at LiDAR pixels after every step, and the
  conventional ``unfold`` propagation per kernel), forward and forward + backward.

Times are medians over ``--repeats`` runs after one warm-up run (a second table gives the best runs, the more robust
figure on a machine shared with other work); on the GPU ``torch.cuda.synchronize`` precedes every clock reading.
Inputs are the synthetic street scene of ``oasis-dc demo`` (64-line LiDAR, a simulated monocular disparity), resized
to each image size.

Run: ``python benchmarks/bench_model.py`` (CPU: 240x320 at batch 1 and 8, 352x1216 at batch 1; about 5 minutes on
one core of the 2-core build machine). ``--full`` adds 352x1216 at batch 8 (slow on a CPU, and about 14 GB of memory
for the training step); ``--sizes`` / ``--batches`` choose the grid; ``--threads 1`` gives steadier CPU figures on a
machine shared with other work (with every core busy elsewhere, a multi-threaded run stalls at each parallel
region); ``--device cuda`` runs on a GPU.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import resource
import statistics
import subprocess
import sys
import time

import torch
from torch import nn
from torch.nn import functional as nnf

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from _opcount import count_ops  # noqa: E402

from oasis_modules.losses import DepthCompletionLoss  # noqa: E402
from oasis_modules.oasisdc import OASISDC  # noqa: E402
from oasis_modules.poisson import anchor_mask  # noqa: E402
from oasis_modules.synthetic import SyntheticDepthCompletion  # noqa: E402


# ------------------------------------------------------------------------------------------ the reference
class CSPNRefiner(nn.Module):
    """A plain CSPN-style multi-kernel propagation (CSPN / CSPN++), the baseline of this benchmark."""

    def __init__(self, feature_channels: int, kernel_sizes=(3, 5, 7), iterations: int = 6, d_max: float = 80.0):
        super().__init__()
        self.kernel_sizes = tuple(kernel_sizes)
        self.iterations = iterations
        self.d_max = d_max
        self.affinity = nn.ModuleList(nn.Conv2d(feature_channels, k * k - 1, 3, padding=1) for k in kernel_sizes)
        self.gate = nn.Conv2d(feature_channels, len(kernel_sizes), 3, padding=1)

    def forward(self, features: torch.Tensor, init: torch.Tensor, sparse: torch.Tensor) -> torch.Tensor:
        b, _, h, w = init.shape
        mask = (sparse > 0).to(init.dtype)
        gates = torch.softmax(self.gate(features), 1)
        kernels = []
        for conv, k in zip(self.affinity, self.kernel_sizes, strict=True):
            a = conv(features)
            a = a / a.abs().sum(1, keepdim=True).clamp_min(1e-6)  # CSPN normalisation: sum |a| = 1
            centre = 1 - a.sum(1, keepdim=True)
            half = (k * k - 1) // 2
            kernels.append(torch.cat([a[:, :half], centre, a[:, half:]], 1))  # centre in the middle of the window
        depth = init
        for _ in range(self.iterations):
            mixed = 0
            for i, (kernel, k) in enumerate(zip(kernels, self.kernel_sizes, strict=True)):
                patches = nnf.unfold(depth, k, padding=k // 2).view(b, k * k, h, w)
                patches = torch.cat([patches[:, : k * k // 2], init, patches[:, k * k // 2 + 1 :]], 1)
                mixed = mixed + gates[:, i : i + 1] * (kernel * patches).sum(1, keepdim=True)
            depth = mask * sparse + (1 - mask) * mixed
        return depth.clamp(0, self.d_max)


# ------------------------------------------------------------------------------------------ measuring
def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _time_ms(fn, repeats: int, device: torch.device) -> dict:
    """Median and best of ``repeats`` timed runs after one warm-up run, in milliseconds."""
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        _sync(device)
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return {"median": 1e3 * statistics.median(times), "min": 1e3 * min(times)}


def _rss_mb() -> float:
    # ru_maxrss is in kilobytes on Linux
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _current_rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


class _Peak:
    """Peak memory of a block: GPU allocator peak, or growth of the CPU process's peak resident set.

    On the CPU this is exact only for the first block that raises the process's peak, so the measured blocks run
    first and in increasing order of memory.
    """

    def __init__(self, device: torch.device):
        self.device = device

    def __enter__(self):
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            torch.cuda.reset_peak_memory_stats(self.device)
            self.base = torch.cuda.memory_allocated(self.device) / 2**20
        else:
            self.base = _current_rss_mb()
        return self

    def __exit__(self, *exc):
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            self.mb = torch.cuda.max_memory_allocated(self.device) / 2**20 - self.base
        else:
            self.mb = _rss_mb() - self.base


def _inputs(height: int, width: int, batch: int, device: torch.device):
    kind = "street" if width > 2 * height else "indoor"  # 352x1216 KITTI-like, 240x320 NYU-like
    item = SyntheticDepthCompletion(kind, "test", 1, height=height, width=width)[0]

    def rep(x):
        return x.unsqueeze(0).repeat(batch, 1, 1, 1).contiguous().to(device)

    return rep(item["image"]), rep(item["sparse"]), rep(item["relative"]), rep(item["gt"])


def measure(height: int, width: int, batch: int, device: torch.device, repeats: int) -> dict:
    torch.manual_seed(0)
    model = OASISDC().to(device)
    cspn = CSPNRefiner(model.head.out_channels, model.refiner.kernel_sizes, model.refiner.iterations).to(device)
    image, sparse, relative, depth = _inputs(height, width, batch, device)
    loss_fn = DepthCompletionLoss()
    res: dict = {
        "size": f"{height}x{width}",
        "batch": batch,
        "params": sum(p.numel() for p in model.parameters()),
        "params_head": sum(p.numel() for p in model.head.parameters()),
        "params_refiner": sum(p.numel() for p in model.refiner.parameters()),
        "params_cspn": sum(p.numel() for p in cspn.parameters()),
    }

    def step():
        model.zero_grad(set_to_none=True)
        loss_fn(model(image, sparse, relative).depth, depth).backward()

    # peaks first, before anything else has raised the process's peak: inference, then a training step
    model.eval()
    with torch.no_grad(), _Peak(device) as peak:
        model(image, sparse, relative)
    res["peak_fwd_mb"] = peak.mb
    model.train()
    with _Peak(device) as peak:
        step()
    res["peak_train_mb"] = peak.mb

    with torch.no_grad():
        prior, guide = model.compute_prior(sparse, relative)
        mask = anchor_mask(sparse)
        init, feats = model.head(image, prior, guide, mask)
    model.eval()
    with torch.no_grad():
        res["ops"] = {
            "prior": count_ops(lambda: model.compute_prior(sparse, relative)),
            "head": count_ops(lambda: model.head(image, prior, guide, mask)),
            "refiner": count_ops(lambda: model.refiner(feats, init, sparse)),
            "forward": count_ops(lambda: model(image, sparse, relative)),
            "cspn": count_ops(lambda: cspn(feats, init, sparse)),
        }
        res["prior_ms"] = _time_ms(lambda: model.compute_prior(sparse, relative), repeats, device)
        res["head_ms"] = _time_ms(lambda: model.head(image, prior, guide, mask), repeats, device)
        res["refiner_ms"] = _time_ms(lambda: model.refiner(feats, init, sparse), repeats, device)
        res["cspn_ms"] = _time_ms(lambda: cspn(feats, init, sparse), repeats, device)
        res["fwd_ms"] = _time_ms(lambda: model(image, sparse, relative), repeats, device)
    model.train()
    res["train_ms"] = _time_ms(step, repeats, device)

    feats_g = feats.detach().requires_grad_()

    def refiner_step(module):
        def run():
            module.zero_grad(set_to_none=True)
            feats_g.grad = None
            loss_fn(module(feats_g, init, sparse), depth).backward()

        return run

    res["refiner_train_ms"] = _time_ms(refiner_step(model.refiner), repeats, device)
    res["cspn_train_ms"] = _time_ms(refiner_step(cspn), repeats, device)
    return res


MODES = ("eager", "sync-free", "compile", "reduce-overhead", "graph")
"""Inference modes: the default forward; ``sync_free=True``; ``FrameRunner`` compiled (``torch.compile`` fullgraph,
inductor), compiled with ``mode="reduce-overhead"`` (CUDA graphs by inductor), and captured as a CUDA graph."""


def measure_modes(height: int, width: int, batch: int, device: torch.device, repeats: int, modes) -> dict:
    """Inference time per batch in each mode, the first call's time (compile / capture) and the change of the output."""
    from oasis_modules.runner import FrameRunner

    torch.manual_seed(0)
    model = OASISDC().to(device).eval()
    with torch.no_grad():  # a trained-looking residual: the fresh layer is zero
        model.head.residual.weight.normal_(0, 0.01)
    image, sparse, relative, _ = _inputs(height, width, batch, device)
    res = {"size": f"{height}x{width}", "batch": batch, "modes": {}}
    with torch.no_grad():
        want = model(image, sparse, relative).depth
    for mode in modes:
        if mode in ("reduce-overhead", "graph") and device.type != "cuda":
            continue
        if mode in ("eager", "sync-free"):
            model.sync_free = mode == "sync-free"

            def fn():
                with torch.no_grad():
                    return model(image, sparse, relative)
        else:
            options = {"mode": "reduce-overhead"} if mode == "reduce-overhead" else None
            runner = FrameRunner(model, "cuda-graph" if mode == "graph" else "compile", compile_options=options)

            def fn(runner=runner):
                return runner(image, sparse, relative)

        _sync(device)
        t0 = time.perf_counter()
        got = fn().depth
        _sync(device)
        first = time.perf_counter() - t0
        times = _time_ms(fn, repeats, device)
        res["modes"][mode] = {**times, "first_s": first, "max_change_m": float((got - want).abs().max())}
    return res


# ------------------------------------------------------------------------------------------ driver
def _worker(args) -> None:
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.allocator == "retain":
        from oasis_modules.allocator import retain_freed_memory

        retain_freed_memory()
    device = torch.device(args.device)
    h, w = (int(v) for v in args.worker[0].split("x"))
    if args.modes_worker:
        modes = [m for m in args.modes.split(",") if m]
        print(json.dumps(measure_modes(h, w, int(args.worker[1]), device, args.repeats, modes)))
        return
    print(json.dumps(measure(h, w, int(args.worker[1]), device, args.repeats)))


def _modes_table(rows: list[dict], device: str) -> None:
    print(f"\n## Inference modes, {device}: ms per batch (median), frames per second, against eager in the same run")
    print("| size | batch | mode | ms per batch | ms per frame | frames / s | time / eager | first call [s] "
          "| max change vs eager [m] |")  # fmt: skip
    print("| --- | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for row in rows:
        eager = row["modes"].get("eager", {}).get("median")
        for mode, m in row["modes"].items():
            ratio = f"{m['median'] / eager:.2f}" if eager else "n/a"
            print(f"| {row['size']} | {row['batch']} | {mode} | {m['median']:.1f} | {m['median'] / row['batch']:.2f} "
                  f"| {1e3 * row['batch'] / m['median']:.1f} | {ratio} | {m['first_s']:.1f} "
                  f"| {m['max_change_m']:.2e} |")  # fmt: skip


_TIMES = ("prior_ms", "head_ms", "refiner_ms", "fwd_ms", "train_ms", "cspn_ms", "refiner_train_ms", "cspn_train_ms")


def _table(rows: list[dict], device: str, stat: str) -> None:
    label = "medians" if stat == "median" else "best runs"
    print(f"\n## OASISDC, default configuration, {device}; times in ms ({label}), memory in MB")
    print(
        "| size | batch | prior | head | refiner | **forward** | **fwd + bwd** | peak fwd | peak fwd + bwd "
        "| CSPN refiner fwd | refiner / CSPN fwd | refiner fwd + bwd | CSPN fwd + bwd |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for row in rows:
        t = {k: row[k][stat] for k in _TIMES}
        print(
            f"| {row['size']} | {row['batch']} | {t['prior_ms']:.1f} | {t['head_ms']:.1f} | {t['refiner_ms']:.1f} "
            f"| **{t['fwd_ms']:.1f}** | **{t['train_ms']:.1f}** | {row['peak_fwd_mb']:.0f} "
            f"| {row['peak_train_mb']:.0f} | {t['cspn_ms']:.1f} | {t['refiner_ms'] / t['cspn_ms']:.2f} "
            f"| {t['refiner_train_ms']:.1f} | {t['cspn_train_ms']:.1f} |"
        )


def _ops_table(rows: list[dict]) -> None:
    print("\n## Operations per inference forward (kernel-launching / all ATen calls, views included)")
    print("| size | batch | prior | head | refiner | **forward** | CSPN refiner |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for row in rows:
        o = row["ops"]
        cells = [f"{o[k]['kernels']:,} / {o[k]['calls']:,}" for k in ("prior", "head", "refiner", "forward", "cspn")]
        cells[3] = f"**{cells[3]}**"
        print(f"| {row['size']} | {row['batch']} | " + " | ".join(cells) + " |")


def _summary(rows: list[dict]) -> None:
    r = rows[0]
    print(
        f"\nLearnable parameters: OASISDC {r['params']:,} (head {r['params_head']:,}, refiner "
        f"{r['params_refiner']:,}, prior 0); the CSPN-style refiner {r['params_cspn']:,}."
    )
    for r in rows:
        fwd = r["fwd_ms"]["median"]
        print(f"- {r['size']} batch {r['batch']}: {fwd / r['batch']:.1f} ms per frame (median forward)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--sizes", default="240x320,352x1216", help="comma-separated HxW")
    parser.add_argument("--batches", default="1,8", help="comma-separated batch sizes")
    parser.add_argument("--full", action="store_true", help="on the CPU, also run 352x1216 at batch 8")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument(
        "--threads", type=int, default=0, help="CPU threads (0: torch's default); 1 is steadier on a shared machine"
    )
    parser.add_argument(
        "--modes",
        default=None,
        help=f"comma-separated inference modes to compare, of {','.join(MODES)} (default: eager,sync-free,compile on "
        "the CPU, all on a GPU; 'none' skips the comparison)",
    )
    parser.add_argument(
        "--allocator",
        choices=("default", "retain"),
        default="default",
        help="glibc malloc as it is, or oasis_modules.retain_freed_memory() in every worker (what the CLI does)",
    )
    parser.add_argument("--only-modes", action="store_true", help="only the inference-mode comparison")
    parser.add_argument("--worker", nargs=2, metavar=("HxW", "BATCH"), help=argparse.SUPPRESS)
    parser.add_argument("--modes-worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.modes is None:
        args.modes = ",".join(MODES if args.device.startswith("cuda") else MODES[:3])
    if args.worker:
        _worker(args)
        return
    sizes = [s.strip() for s in args.sizes.split(",") if s.strip()]
    batches = [int(b) for b in args.batches.split(",") if b.strip()]
    grid = [(s, b) for s in sizes for b in batches]
    if args.device == "cpu" and not args.full:
        grid = [(s, b) for s, b in grid if not (s == "352x1216" and b > 1)]
    threads = args.threads or torch.get_num_threads()
    name = torch.cuda.get_device_name(0) if args.device.startswith("cuda") else f"CPU, {threads} thread(s)"
    print(f"# bench_model: torch {torch.__version__}, {name}")
    load_before = os.getloadavg()[0]
    print(f"# glibc malloc: {args.allocator}")
    rows, mode_rows = [], []
    cmd = [sys.executable, __file__, "--device", args.device, "--repeats", str(args.repeats)]
    cmd += ["--threads", str(args.threads), "--allocator", args.allocator, "--modes", args.modes]
    for size, batch in grid:
        for extra, out in ([] if args.only_modes else [([], rows)]) + (
            [] if args.modes == "none" else [(["--modes-worker"], mode_rows)]
        ):
            t0 = time.perf_counter()
            proc = subprocess.run([*cmd, *extra, "--worker", size, str(batch)], capture_output=True, text=True)
            if proc.returncode != 0:
                print(f"{size} batch {batch} {extra}: failed\n{proc.stderr[-2000:]}")
                continue
            out.append(json.loads(proc.stdout.strip().splitlines()[-1]))
            print(f"  measured {size} batch {batch} {extra} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    if mode_rows:
        _modes_table(mode_rows, name)
    if rows:
        _table(rows, name, "median")
        _table(rows, name, "min")
        _ops_table(rows)
        _summary(rows)
    load = max(load_before, os.getloadavg()[0])
    print(f"\nLoad average (1 min) around the run: {load_before:.1f} before, {os.getloadavg()[0]:.1f} after.")
    if args.device == "cpu" and load > (os.cpu_count() or 1):
        print("Warning: the machine had other work during the run; the CPU times above are inflated and noisy.")
    if args.device == "cpu" and not args.full:
        print("\n(352x1216 at batch > 1 skipped on the CPU; --full runs it)")


if __name__ == "__main__":
    main()
