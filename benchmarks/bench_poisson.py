"""Speed and accuracy of the Poisson prior solver against the references, all measured in the same run.

Cases: a KITTI-like frame (352x1216, 64 scan lines, about 6 % of pixels known), an NYU-like frame (480x640, 500 random
points), and, when ``../shared/data`` is present, the real KITTI frame 0000000005 (its own 64-beam LiDAR pattern,
bottom-centre 1216x352 crop). Methods:

* ``poisson_prior``: this package (multigrid-preconditioned CG, float32, the default tol 1e-6; also tol 1e-4);
* ``scipy spsolve``: the exact direct solve (float64), the reference for the error column;
* ``pyamg``: smoothed-aggregation AMG as a CG preconditioner, setup + solve, tol 1e-5;
* ``Jacobi-CG``: the paper's solver (it names CG, no preconditioner and no tolerance), a plain Jacobi-preconditioned
  CG (the same as plain CG here: the diagonal is constant) at tol 1e-5 (our choice), written simply in torch.

Run: ``python benchmarks/bench_poisson.py`` (about two minutes on a 2-core CPU); ``--quick`` for fewer repeats;
``--large`` adds the 2048x2048 convergence table; ``--device cuda`` runs ``poisson_prior`` and Jacobi-CG on a GPU
(synchronised before every clock reading). Times are medians; ratios are against ``poisson_prior``.
"""

from __future__ import annotations

import argparse
import importlib.util
import pathlib
import statistics
import sys
import time

import numpy as np
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))  # the SciPy oracle of the tests

from _poisson_reference import laplacian_system, poisson_prior_scipy  # noqa: E402

from oasis_modules import align_scale_shift, poisson_prior  # noqa: E402
from oasis_modules.synthetic import (  # noqa: E402
    indoor_scene,
    simulate_lidar,
    simulate_relative_depth,
    street_scene,
    uniform_samples,
)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _median_time(fn, repeats: int, device: torch.device | None = None):
    device = device or torch.device("cpu")
    times, out = [], None
    for _ in range(repeats):
        _sync(device)
        t0 = time.perf_counter()
        out = fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def jacobi_cg(guide: torch.Tensor, sparse: torch.Tensor, tol: float = 1e-5, max_iter: int = 20000):
    """The paper's solver, simply: per image, Jacobi-preconditioned CG on ``A_UU x_U = (L E - L v_known)_U``."""
    g, s = guide[0, 0].double(), sparse[0, 0].double()
    known = s > 0
    known[0, :] = known[-1, :] = known[:, 0] = known[:, -1] = True
    unknown = (~known).double()
    v = torch.where(s > 0, s, g) * (1 - unknown)

    def lap(x):
        p = torch.nn.functional.pad(x, (1, 1, 1, 1))
        return 4 * x - (p[:-2, 1:-1] + p[2:, 1:-1] + p[1:-1, :-2] + p[1:-1, 2:])

    def a_op(x):
        return unknown * lap(unknown * x)

    b = unknown * (lap(g) - lap(v))
    x = unknown * g  # warm start from the guide
    r = b - a_op(x)
    z = r / 4
    p = z.clone()
    rz = (r * z).sum()
    bn = b.norm()
    it = 0
    while it < max_iter and r.norm() > tol * bn:
        ap = a_op(p)
        alpha = rz / (p * ap).sum()
        x = x + alpha * p
        r = r - alpha * ap
        z = r / 4
        rz_new = (r * z).sum()
        p = z + (rz_new / rz) * p
        rz = rz_new
        it += 1
    return (x * unknown + v).float()[None, None], it


def pyamg_solve(guide: torch.Tensor, sparse: torch.Tensor, tol: float = 1e-5):
    import pyamg

    g, s = guide[0, 0].double().numpy(), sparse[0, 0].double().numpy()
    anchors = s > 0
    known = anchors.copy()
    known[0, :] = known[-1, :] = known[:, 0] = known[:, -1] = True
    unknown = ~known
    a, _ = laplacian_system(unknown)
    v = np.where(anchors, s, g) * known

    def lap(x):
        p = np.pad(x, 1)
        return 4 * x - (p[:-2, 1:-1] + p[2:, 1:-1] + p[1:-1, :-2] + p[1:-1, 2:])

    rhs = (lap(g) - lap(v))[unknown]
    ml = pyamg.smoothed_aggregation_solver(a)
    residuals: list[float] = []
    x = ml.solve(rhs, x0=g[unknown], tol=tol, accel="cg", residuals=residuals, maxiter=500)
    out = v.copy()
    out[unknown] = x
    return torch.from_numpy(out).float()[None, None], len(residuals) - 1


def kitti_like(seed: int = 0):
    scene = street_scene(seed, 352, 1216)
    return scene.depth, simulate_lidar(scene, 64, seed=seed), simulate_relative_depth(scene.depth, seed=seed)


def nyu_like(seed: int = 0):
    scene = indoor_scene(seed, 480, 640)
    return scene.depth, uniform_samples(scene.depth, 500, seed=seed), simulate_relative_depth(scene.depth, seed=seed)


def kitti_real():
    """Frame 5 of ``../shared/data/kitti_dc``: its real LiDAR, with the simulated map of ``real_samples.py``."""
    from real_samples import real_tasks

    tasks = [t for t in real_tasks(sets=("kitti_dc",)) if t["name"] == "0000000005"]
    return (tasks[0]["gt"], tasks[0]["sparse"], tasks[0]["relative"]) if tasks else None


def run_case(name: str, depth, sparse, relative, repeats: int, rows: list, device: torch.device):
    guide, _, _ = align_scale_shift(relative, sparse, d_max=80.0)
    exact = torch.from_numpy(poisson_prior_scipy(guide, sparse)).float()
    frac = float((sparse > 0).float().mean())
    print(f"\n## {name}: {tuple(guide.shape[-2:])}, {100 * frac:.1f} % of pixels known")
    results = []
    gd, sd = guide.to(device), sparse.to(device)

    def max_err(out):
        return (out.cpu() - exact).abs().max().item()

    def ours(**kw):
        return poisson_prior(gd, sd, return_info=True, **kw)

    t_ours, (out, info) = _median_time(ours, repeats, device)
    results.append(("poisson_prior (tol 1e-6)", t_ours, max_err(out), int(info.iterations[0])))
    t, (out, info) = _median_time(lambda: ours(tol=1e-4), repeats, device)
    results.append(("poisson_prior (tol 1e-4)", t, max_err(out), int(info.iterations[0])))
    batch = 8
    gb, sb = gd.expand(batch, -1, -1, -1).contiguous(), sd.expand(batch, -1, -1, -1).contiguous()
    t, outb = _median_time(lambda: poisson_prior(gb, sb), max(repeats // 2, 1), device)
    results.append((f"poisson_prior batch {batch}, per frame", t / batch, max_err(outb), None))
    t, _ = _median_time(lambda: poisson_prior_scipy(guide, sparse), max(repeats // 2, 1))
    results.append(("scipy spsolve (exact)", t, 0.0, None))
    if importlib.util.find_spec("pyamg") is not None:
        t, (out, its) = _median_time(lambda: pyamg_solve(guide, sparse), max(repeats // 2, 1))
        results.append(("pyamg SA + CG, tol 1e-5", t, (out - exact).abs().max().item(), its))
    else:
        print("(pyamg is not installed: its row is left out)")
    t, (out, its) = _median_time(lambda: jacobi_cg(gd, sd), max(repeats // 2, 1), device)
    results.append(("Jacobi-CG (the paper's CG), tol 1e-5", t, max_err(out), its))
    print("| method | time [ms] | ratio to poisson_prior | max error vs exact [mm] | iterations |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for label, t, err, its in results:
        its_s = "" if its is None else str(its)
        print(f"| {label} | {1e3 * t:.1f} | {t / t_ours:.2f} | {1e3 * err:.3f} | {its_s} |")
        rows.append((name, label, t, t / t_ours, err, its))


def large_table():
    print("\n## Convergence at 2048x2048 (float32, default tol 1e-6 and max_iter)")
    print("| pattern | iterations | converged | true residual | time [s] |")
    print("| --- | ---: | --- | ---: | ---: |")
    h = w = 2048
    g = torch.Generator().manual_seed(0)
    guide = 5 + torch.rand(1, 1, h, w, generator=g)
    patterns = {}
    m = torch.zeros(1, 1, h, w, dtype=torch.bool)
    m[0, 0, h // 2, w // 3] = True
    patterns["single anchor"] = m
    m = torch.zeros(h * w, dtype=torch.bool)
    m[torch.randperm(h * w, generator=g)[:500]] = True
    patterns["500 random points"] = m.view(1, 1, h, w)
    m = torch.zeros(1, 1, h, w, dtype=torch.bool)
    m[0, 0, h // 3 :: 12, ::3] = True
    patterns["scan lines, 3 % known"] = m
    patterns["50 % random"] = torch.rand(1, 1, h, w, generator=g) < 0.5
    for label, mask in patterns.items():
        sparse = torch.where(mask, guide + 3 * torch.rand(1, 1, h, w, generator=g), torch.zeros_like(guide))
        t0 = time.perf_counter()
        _, info = poisson_prior(guide, sparse, return_info=True)
        dt = time.perf_counter() - t0
        print(
            f"| {label} | {int(info.iterations[0])} | {bool(info.converged[0])} | {float(info.residual[0]):.1e} "
            f"| {dt:.2f} |"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats")
    parser.add_argument("--large", action="store_true", help="add the 2048x2048 convergence table")
    parser.add_argument("--device", default="cpu", help="where poisson_prior and Jacobi-CG run (scipy, pyamg: CPU)")
    args = parser.parse_args()
    repeats = 3 if args.quick else 9
    device = torch.device(args.device)
    torch.set_num_threads(max(torch.get_num_threads(), 1))
    where = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    print(f"# bench_poisson: torch {torch.__version__}, {torch.get_num_threads()} threads, {where}")
    rows: list = []
    run_case("KITTI-like (generated street, simulated 64-beam LiDAR)", *kitti_like(), repeats, rows, device)
    run_case("NYU-like (generated room, 500 random points)", *nyu_like(), repeats, rows, device)
    real = kitti_real()
    if real is not None:
        run_case("KITTI real LiDAR pattern (shared/data frame 5)", *real, repeats, rows, device)
    else:
        print("\n(../shared/data absent: the real KITTI case is skipped)")
    if args.large:
        large_table()


if __name__ == "__main__":
    main()
