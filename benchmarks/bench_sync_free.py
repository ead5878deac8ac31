"""What the sync-free path costs in eager mode: alignment, prior and whole model, default against ``sync_free=True``.

Both run alternately in one process on the same KITTI-like frame (uniform random anchors, 5.5 % of the pixels, a
smooth scene and its affine disparity), ``--repeats`` times each after one warm-up, one thread; the table gives the
medians and the ratio. On the CPU the sync-free path does more work (the fit over every pixel instead of the
anchors, 20 fixed solver iterations); it exists for ``torch.compile(fullgraph=True)`` and CUDA graphs, where the
fixed work replaces host reads. ``--device cuda`` synchronises before every clock reading.

Run: ``python benchmarks/bench_sync_free.py`` (about a minute on one CPU core).
"""

from __future__ import annotations

import argparse
import pathlib
import statistics
import sys
import time

import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from oasis_modules import OASISDC, PoissonPrior, align_scale_shift  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--size", default="352x1216")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    h, w = (int(v) for v in args.size.split("x"))
    g = torch.Generator().manual_seed(0)
    depth = 5 + 20 * torch.rand(1, 1, h, w, generator=g)
    depth = torch.nn.functional.avg_pool2d(depth, 9, 1, 4, count_include_pad=False)  # a smooth scene
    sparse = torch.where(torch.rand(1, 1, h, w, generator=g) < 0.055, depth, 0.0).to(device)
    relative = (3.0 / depth + 0.1).to(device)
    image = torch.rand(1, 3, h, w, generator=g).to(device)
    model = OASISDC().to(device).eval()
    with torch.no_grad():
        model.head.residual.weight.normal_(0, 0.01)

    def whole(flag):
        def run():
            model.sync_free = flag
            return model(image, sparse, relative)

        return run

    pairs = {
        "align_scale_shift": [lambda f=f: align_scale_shift(relative, sparse, d_max=80.0, sync_free=f) for f in (0, 1)],
        "PoissonPrior (align + solve)": [PoissonPrior(d_max=80.0, sync_free=f).to(device).__call__ for f in (0, 1)],
        "OASISDC forward": [whole(False), whole(True)],
    }
    times = {k: ([], []) for k in pairs}
    with torch.no_grad():
        for name, fns in pairs.items():
            for fn in fns:  # warm-up
                fn(*(() if name != "PoissonPrior (align + solve)" else (relative, sparse)))
            for _ in range(args.repeats):
                for i, fn in enumerate(fns):
                    args_ = () if name != "PoissonPrior (align + solve)" else (relative, sparse)
                    if device.type == "cuda":
                        torch.cuda.synchronize()
                    t0 = time.perf_counter()
                    fn(*args_)
                    if device.type == "cuda":
                        torch.cuda.synchronize()
                    times[name][i].append(1e3 * (time.perf_counter() - t0))
    where = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {args.threads} thread(s)"
    print(f"# bench_sync_free: {h}x{w}, {int((sparse > 0).sum())} anchors, {where}, medians of {args.repeats}")
    print("| stage | default path [ms] | sync_free=True [ms] | sync-free / default |")
    print("| --- | ---: | ---: | ---: |")
    for name, (a, b) in times.items():
        ma, mb = statistics.median(a), statistics.median(b)
        print(f"| {name} | {ma:.1f} | {mb:.1f} | {mb / ma:.2f} |")


if __name__ == "__main__":
    main()
