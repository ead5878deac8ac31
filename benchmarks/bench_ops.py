"""Operations dispatched per frame, stage by stage, and the CPU time, for this checkout against another one.

On a GPU every ATen operation that is not a view (nor a bare allocation) is at least one kernel launch, and a frame
of a few thousand such operations is bound by launch overhead, not by arithmetic: the count is the figure that
predicts a small frame's GPU latency, and it does not depend on the machine that counts it. This script counts, for
the default ``OASISDC()`` in inference (``torch.no_grad``), the operations of each stage (``align``: the scale and
shift fit; ``poisson``: the Poisson solve on the aligned guide; ``refiner``; ``forward``: the whole model) with a
``TorchDispatchMode``, and times them on the CPU (one thread, medians).

With ``--against PATH`` (another checkout of this repository, e.g. ``git worktree add /tmp/base aba7b44``) it runs
both checkouts in alternating subprocesses, ``--rounds`` times each, and prints both and the time ratio: the reference
measured in the same run.

``--allocator retain`` runs every worker with glibc told to keep freed memory (``oasis_modules.allocator``; the
command line sets it), ``--allocator default retain`` the reference without and this checkout with it.

Run: ``python benchmarks/bench_ops.py --against /tmp/base`` (about 3 minutes on the 2-core build machine).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import subprocess
import sys
import time

_HERE = pathlib.Path(__file__).resolve()
_STAGES = ("align", "poisson", "refiner", "forward")


def _retain_freed_memory() -> None:
    """This checkout's ``oasis_modules.allocator.retain_freed_memory``, loaded by path: the reference may lack it."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("_allocator", _HERE.parents[1] / "oasis_modules" / "allocator.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    if not module.retain_freed_memory():
        raise RuntimeError("--allocator retain needs glibc")


def _worker(repo: str, size: str, allocator: str = "default") -> dict:
    from _opcount import count_ops  # this checkout's counter: it imports only torch

    if allocator == "retain":
        _retain_freed_memory()

    sys.path[:0] = [repo, str(pathlib.Path(repo) / "benchmarks")]
    import torch

    from oasis_modules.alignment import align_scale_shift
    from oasis_modules.oasisdc import OASISDC
    from oasis_modules.poisson import anchor_mask, poisson_prior
    from oasis_modules.synthetic import SyntheticDepthCompletion

    def count(fn) -> list[int]:
        ops = count_ops(fn)
        return [ops["kernels"], ops["calls"]]

    def median_ms(fn, n: int) -> float:
        fn()
        times = []
        for _ in range(n):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return 1e3 * statistics.median(times)

    torch.set_num_threads(1)
    torch.manual_seed(0)
    h, w = (int(v) for v in size.split("x"))
    item = SyntheticDepthCompletion("street" if w > 2 * h else "indoor", "test", 1, height=h, width=w)[0]
    image, sparse, relative = (item[k].unsqueeze(0) for k in ("image", "sparse", "relative"))
    model = OASISDC().eval()
    repeats = 15 if h * w < 50_000 else 5
    with torch.no_grad():
        prior, guide = model.compute_prior(sparse, relative)
        init, feats = model.head(image, prior, guide, anchor_mask(sparse))
        fns = {
            "align": lambda: align_scale_shift(relative, sparse, d_max=model.d_max),
            "poisson": lambda: poisson_prior(guide, sparse),
            "refiner": lambda: model.refiner(feats, init, sparse),
            "forward": lambda: model(image, sparse, relative),
        }
        return {k: {"ops": count(f), "ms": median_ms(f, repeats)} for k, f in fns.items()}


def _run(repo: str, size: str, allocator: str) -> dict:
    proc = subprocess.run(
        [sys.executable, str(_HERE), "--worker", repo, size, allocator], capture_output=True, text=True, check=False
    )
    if proc.returncode != 0:
        raise RuntimeError(f"{repo} at {size} failed:\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--against", help="another checkout of this repository, the reference")
    parser.add_argument("--sizes", default="48x160,352x1216", help="comma-separated HxW")
    parser.add_argument("--rounds", type=int, default=3, help="subprocesses per checkout and size")
    parser.add_argument(
        "--allocator",
        nargs="+",
        choices=("default", "retain"),
        default=["default"],
        help="glibc malloc as it is, or with this checkout's retain_freed_memory() (what the oasis-dc CLI sets), in "
        "both checkouts' workers; two values: the reference with the first, this checkout with the second",
    )
    parser.add_argument("--worker", nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(_worker(*args.worker)))
        return
    repos = {"this checkout": str(_HERE.parents[1])}
    if args.against:
        repos = {"reference": str(pathlib.Path(args.against).resolve()), **repos}
    allocators = dict(zip(repos, args.allocator * 2 if len(args.allocator) == 1 else args.allocator, strict=False))
    print(f"# bench_ops: {', '.join(f'{k} = {v} (glibc malloc: {allocators[k]})' for k, v in repos.items())}")
    for size in (s.strip() for s in args.sizes.split(",") if s.strip()):
        runs: dict[str, list[dict]] = {k: [] for k in repos}
        for _ in range(args.rounds):
            for name, repo in repos.items():
                runs[name].append(_run(repo, size, allocators[name]))
        print(f"\n## {size}, inference: kernel-launching operations / all ATen calls; CPU ms (1 thread, median)")
        names = list(repos)
        head = " | ".join(f"{n} ops | {n} ms" for n in names)
        ratio = " | this / reference time" if len(names) == 2 else ""
        print(f"| stage | {head}{ratio} |")
        print("| --- |" + " ---: | ---: |" * len(names) + (" ---: |" if ratio else ""))
        for stage in _STAGES:
            cells, times = [], []
            for n in names:
                ops = runs[n][0][stage]["ops"]
                t = statistics.median(r[stage]["ms"] for r in runs[n])
                times.append(t)
                cells.append(f"{ops[0]:,} / {ops[1]:,} | {t:.1f}")
            tail = f" | {times[1] / times[0]:.2f}" if ratio else ""
            print(f"| {stage} | " + " | ".join(cells) + tail + " |")


if __name__ == "__main__":
    main()
