"""The real-sample table: every training-free method on the real frames of ``../shared/data``, leak-free maps.

The tasks are those of ``benchmarks/real_samples.py``: real images, real depth and real LiDAR; the monocular map is
simulated (no network can run here) by :func:`oasis_modules.synthetic.surrogate_relative_map`, the recipe
``oasis-dc evaluate --surrogate 1.0`` uses too:

* every method row uses the **leak-free** map, made from the sparse input alone (a harmonic fill of it, distorted by
  the surrogate at strength 1): no scored pixel enters it;
* the rows marked **oracle structure** use the map made from the ground truth instead: an upper bound of what a
  monocular map with the scene's true structure would give, not a method result.

Methods: nearest-neighbour fill, Laplace interpolation, morphological fill, the aligned monocular map, the Poisson
prior (all from :func:`lightning_app.evaluation.method_table`, scored by
:func:`lightning_app.evaluation.evaluate_dataset`: the KITTI devkit convention, per image then averaged, in metres).
No training: the learned rows are not here.

Run: ``OMP_NUM_THREADS=1 python benchmarks/bench_real_samples.py`` (about a minute on one core); it prints a Markdown
table for docs/results/index.md, or a note when ``../shared/data`` is absent.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from real_samples import SHARED, real_tasks  # noqa: E402

from lightning_app.evaluation import evaluate_dataset, method_table  # noqa: E402

ORACLE = " [oracle structure, upper bound]"
MAP_METHODS = ("aligned monocular map", "Poisson prior (training-free)")


class _Frames(torch.utils.data.Dataset):
    """The tasks as dataset items (no batch axis), with ``relative`` taken from ``key``."""

    def __init__(self, tasks: list[dict], key: str = "relative"):
        self.tasks, self.key = tasks, key

    def __len__(self):
        return len(self.tasks)

    def __getitem__(self, i):
        item = {k: (v[0] if isinstance(v, torch.Tensor) else v) for k, v in self.tasks[i].items()}
        item["relative"] = item[self.key]
        return item


def real_sample_rows(tasks: list[dict], oracle: bool = True) -> list[tuple[str, int, str, dict]]:
    """``(set, frames, method, result)`` per set and method: leak-free rows, then the oracle-structure rows."""
    rows = []
    for set_name in dict.fromkeys(t["set"] for t in tasks):
        mine = [t for t in tasks if t["set"] == set_name]
        methods = method_table(mine[0]["d_max"], "disparity")
        for name, r in evaluate_dataset(_Frames(mine), methods).items():
            rows.append((set_name, r["frames"], name, r))
        if oracle:
            upper = {name: methods[name] for name in MAP_METHODS}
            for name, r in evaluate_dataset(_Frames(mine, "relative_oracle"), upper).items():
                rows.append((set_name, r["frames"], name + ORACLE, r))
    return rows


def format_rows(rows: list[tuple[str, int, str, dict]]) -> str:
    lines = [
        "| set | frames | method | RMSE [m] | MAE [m] | time per frame [ms] |",
        "| --- | ---: | --- | ---: | ---: | ---: |",
    ]
    for set_name, frames, name, r in rows:
        lines.append(
            f"| {set_name} | {frames} | {name} | {r['rmse_m']:.3f} | {r['mae_m']:.3f} | "
            f"{1e3 * r['seconds_per_frame']:.0f} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=pathlib.Path, default=SHARED, help="the shared data folder")
    parser.add_argument("--no-oracle", action="store_true", help="leave out the oracle-structure rows")
    args = parser.parse_args()
    t0 = time.perf_counter()
    tasks = real_tasks(args.root)
    if not tasks:
        print(f"({args.root} absent: no real samples to score)")
        return
    print(f"# bench_real_samples: torch {torch.__version__}, {torch.get_num_threads()} threads, CPU")
    print(f"# {len(tasks)} frames loaded and their maps simulated in {time.perf_counter() - t0:.0f} s\n")
    print(format_rows(real_sample_rows(tasks, oracle=not args.no_oracle)))


if __name__ == "__main__":
    main()
