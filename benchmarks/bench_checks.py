"""The cost of ``OASISDC``'s input checks: one forward (and forward + backward) at a small size, a revision against
the working tree, in one run.

At 64x64 the arithmetic is small, so the time of a forward is mostly the checks, the host reads and the dispatch of
small operations: what checking each input once (instead of in every stage) saves shows there. The script checks out
``--base`` (default ``HEAD``) into a temporary ``git worktree`` (removed at the end) and times the same model on the
same seeded inputs in fresh subprocesses, alternating base and working tree, one thread each
(``OMP_NUM_THREADS=1``). Each subprocess reports the median of ``--iters`` timed calls after a warm-up; the table
gives the median over ``--repeats`` subprocesses per tree.

Usage::

    python benchmarks/bench_checks.py                 # HEAD against the working tree
    python benchmarks/bench_checks.py --base HEAD~3 --repeats 9
"""  # noqa: D205

from __future__ import annotations

import argparse
import json
import os
import pathlib
import shutil
import statistics
import subprocess
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parents[1]

WORKER = r"""
import json, statistics, sys, timeit
sys.path.insert(0, sys.argv[1])
import torch
torch.set_num_threads(1)
from oasis_modules import OASISDC

size, iters, sync_free = int(sys.argv[2]), int(sys.argv[3]), sys.argv[4] == "1"
g = torch.Generator().manual_seed(0)
yy, xx = torch.meshgrid(torch.linspace(0, 1, size), torch.linspace(0, 1, size), indexing="ij")
depth = (4.0 + 20.0 * yy + 3.0 * torch.sin(6.0 * xx)).view(1, 1, size, size)
sparse = torch.zeros_like(depth)
noise = 0.01 * torch.randn(1, 1, (size + 3) // 4, (size + 2) // 3, generator=g)
sparse[..., ::4, ::3] = depth[..., ::4, ::3] * (1 + noise)
relative = 1.0 / depth + 0.01 * torch.rand(depth.shape, generator=g)
image = torch.rand(1, 3, size, size, generator=g)
torch.manual_seed(0)
model = OASISDC(d_max=80.0, sync_free=sync_free)

def forward():
    with torch.no_grad():
        model(image, sparse, relative)

def forward_backward():
    model.zero_grad(set_to_none=True)
    model(image, sparse, relative).depth.sum().backward()

out = {}
for name, step in (("forward", forward), ("forward+backward", forward_backward)):
    timeit.repeat(step, number=1, repeat=3)  # warm-up
    out[name] = statistics.median(timeit.repeat(step, number=1, repeat=iters))

from torch.utils._python_dispatch import TorchDispatchMode

class Count(TorchDispatchMode):
    ops = reads = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        Count.ops += 1
        Count.reads += func.overloadpacket.__name__ in ("_local_scalar_dense", "item", "is_nonzero", "nonzero")
        return func(*args, **(kwargs or {}))

tolist = torch.Tensor.tolist

def counted_tolist(self):  # a host read that does not go through the dispatcher
    Count.reads += 1
    return tolist(self)

torch.Tensor.tolist = counted_tolist
with Count():
    forward()
torch.Tensor.tolist = tolist
out["ops"], out["reads"] = Count.ops, Count.reads
print(json.dumps(out))
"""


def _run(tree: pathlib.Path, size: int, iters: int, sync_free: bool) -> dict[str, float]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    args = [sys.executable, "-c", WORKER, str(tree), str(size), str(iters), "1" if sync_free else "0"]
    done = subprocess.run(args, env=env, cwd=tree, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise SystemExit(f"the worker failed in {tree}:\n{done.stderr}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--base", default="HEAD", help="the revision to compare the working tree against")
    parser.add_argument("--size", type=int, default=64, help="image side in pixels")
    parser.add_argument("--repeats", type=int, default=7, help="subprocesses per tree (alternating)")
    parser.add_argument("--iters", type=int, default=20, help="timed calls per subprocess")
    args = parser.parse_args()
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="bench_checks_"))
    base_tree = tmp / "base"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "--quiet", str(base_tree), args.base],
                   check=True)  # fmt: skip
    try:
        rows, counts = [], []
        for sync_free in (False, True):
            results: dict[str, dict[str, list[float]]] = {"base": {}, "current": {}}
            for _ in range(args.repeats):
                for label, tree in (("base", base_tree), ("current", ROOT)):
                    for case, seconds in _run(tree, args.size, args.iters, sync_free).items():
                        results[label].setdefault(case, []).append(seconds)
            counts.append((sync_free, {label: (r["ops"][0], r["reads"][0]) for label, r in results.items()}))
            for case in ("forward", "forward+backward"):
                base = statistics.median(results["base"][case])
                current = statistics.median(results["current"][case])
                rows.append((f"{case}{' (sync_free)' if sync_free else ''}", base, current))
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base_tree)], check=False)
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"OASISDC() at {args.size}x{args.size}, CPU, 1 thread; medians of {args.repeats} x {args.iters} calls")
    print(f"base: {args.base}; current: the working tree")
    print(f"| {'case':<30} | {'base ms':>8} | {'current ms':>10} | {'current / base':>14} |")
    print(f"|{'-' * 32}|{'-' * 10}|{'-' * 12}|{'-' * 16}|")
    for case, base, current in rows:
        print(f"| {case:<30} | {base * 1e3:8.2f} | {current * 1e3:10.2f} | {current / base:14.3f} |")
    print()
    print("one forward, counted: ATen operations dispatched, and host reads among them")
    print(f"| {'case':<30} | {'base ops':>8} | {'current ops':>11} | {'base reads':>10} | {'current reads':>13} |")
    print(f"|{'-' * 32}|{'-' * 10}|{'-' * 13}|{'-' * 12}|{'-' * 15}|")
    for sync_free, c in counts:
        case = "forward (sync_free)" if sync_free else "forward"
        (base_ops, base_reads), (ops, reads) = c["base"], c["current"]
        print(f"| {case:<30} | {base_ops:8d} | {ops:11d} | {base_reads:10d} | {reads:13d} |")


if __name__ == "__main__":
    main()
