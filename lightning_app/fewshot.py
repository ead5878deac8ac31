"""``oasis-dc fewshot``: the paper's few-shot protocol, every regime and seed, with a results table.

For each regime (1, 10, 100 shots, one sequence) and each seed it fits the model from the regime's config (the subset
drawn with that seed, the run seeded with it), tests the selected checkpoint (the best on the held-out frames, or the
last one for 1-shot), and appends a row. The rows go to ``results.csv``; ``results.md`` holds the mean and standard
deviation per regime in the paper's layout. Both are rewritten atomically after every run, so an interrupted
protocol keeps what it finished, and a rerun skips the runs whose rows exist.
"""

from __future__ import annotations

import argparse
import csv
import io
import math
import warnings
from pathlib import Path

from lightning_app.datamodule import DepthCompletionDataModule
from lightning_app.module import OASISLitModule
from lightning_app.train_cli import CONFIG_DIR, OASISCLI
from lightning_app.writer import atomic_write

__all__ = ["REGIMES", "fewshot_main", "summarize"]

REGIMES = {"1": "1shot", "10": "10shot", "100": "100shot", "seq": "1seq"}
_LABELS = {"1shot": "1-shot", "10shot": "10-shot", "100shot": "100-shot", "1seq": "1-sequence"}
_COLUMNS = [("test/rmse_mm", "RMSE [mm]"), ("test/mae_mm", "MAE [mm]"), ("test/irmse_1km", "iRMSE [1/km]"),
            ("test/imae_1km", "iMAE [1/km]")]  # fmt: skip


def _config_for(prefix: str, regime: str) -> Path:
    path = Path(f"{prefix}_{regime}.yaml")
    if path.exists():
        return path
    bundled = CONFIG_DIR / f"{prefix}_{regime}.yaml"
    if bundled.exists():
        return bundled
    raise FileNotFoundError(
        f"no config for regime {regime!r}: expected {path} or {bundled} (the --config prefix names a family of "
        f"files <prefix>_{{1shot,10shot,100shot,1seq}}.yaml; bundled families: kitti, nyu, synthetic_street, "
        f"synthetic_indoor)."
    )


def _read_rows(path: Path) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def _write_rows(path: Path, rows: list[dict[str, str]]) -> None:
    fields = sorted({k for r in rows for k in r}, key=lambda k: (k not in ("regime", "seed", "checkpoint"), k))
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=fields)
    writer.writeheader()
    writer.writerows(rows)
    atomic_write(path, lambda f: f.write(buf.getvalue().encode()))


def summarize(rows: list[dict[str, str]]) -> str:
    """The Markdown table: one line per regime, ``mean ± std`` over the seeds (sample standard deviation)."""
    lines = ["| regime | seeds | " + " | ".join(label for _, label in _COLUMNS) + " |"]
    lines.append("| --- | ---: |" + " ---: |" * len(_COLUMNS))
    for regime in REGIMES.values():
        mine = [r for r in rows if r["regime"] == regime]
        if not mine:
            continue
        cells = []
        for key, _ in _COLUMNS:
            vals = [float(r[key]) for r in mine if r.get(key) not in (None, "")]
            if not vals:
                cells.append("-")
                continue
            mean = sum(vals) / len(vals)
            digits = 1 if "mm" in key else 2
            if len(vals) == 1:  # one seed has no spread: say so rather than print a standard deviation of 0
                cells.append(f"{mean:.{digits}f} ± n/a")
                continue
            std = math.sqrt(sum((v - mean) ** 2 for v in vals) / (len(vals) - 1))
            cells.append(f"{mean:.{digits}f} ± {std:.{digits}f}")
        lines.append(f"| {_LABELS[regime]} | {len(mine)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _run_one(config: Path, regime: str, seed: int, out: Path, overrides: list[str]) -> dict[str, str]:
    run_dir = out / regime / f"seed{seed}"
    args = [
        "--config",
        str(config),
        f"--seed_everything={seed}",
        f"--data.subset_seed={seed}",
        f"--data.subset_dir={out / 'subsets'}",
        f"--trainer.default_root_dir={run_dir}",
        *overrides,
    ]
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="LightningCLI's args parameter is intended")
        cli = OASISCLI(
            OASISLitModule,
            DepthCompletionDataModule,
            args=args,
            run=False,
            save_config_kwargs={"overwrite": True},
            auto_configure_optimizers=False,
        )
    cli.trainer.fit(cli.model, cli.datamodule)
    ckpt = cli.trainer.checkpoint_callback
    chosen = (ckpt.best_model_path or ckpt.last_model_path) if ckpt is not None else ""
    results = cli.trainer.test(cli.model, cli.datamodule, ckpt_path=chosen or None, verbose=False)
    row = {"regime": regime, "seed": str(seed), "overrides": " ".join(overrides), "checkpoint": chosen}
    for key, value in (results[0] if results else {}).items():
        row[key] = f"{float(value):.6g}"
    return row


def fewshot_main(argv: list[str]) -> int:
    """Parse the ``fewshot`` options and run the protocol; further ``--section.key=value`` go to every run."""
    parser = argparse.ArgumentParser(
        prog="oasis-dc fewshot",
        description=__doc__.splitlines()[0].replace("``", ""),
        epilog="Further options in the form --section.key=value (--trainer.max_steps=100, --data.root=/data/kitti, "
        "--model.lr=0.001, ...) pass through to every run's `oasis-dc fit`; `oasis-dc fit --help` lists them.",
    )
    parser.add_argument("--config", required=True, help="config family prefix, e.g. kitti or path/to/mine")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5], help="subset seeds (default 1-5)")
    parser.add_argument(
        "--shots", nargs="+", default=["1", "10", "100"], choices=sorted(REGIMES), help="regimes (default 1 10 100)"
    )
    parser.add_argument("--sequence", action="store_true", help="also run the one-sequence regime")
    parser.add_argument("--out", default="outputs/fewshot", help="output folder (runs, subsets, results)")
    args, overrides = parser.parse_known_args(argv)
    bad = [o for o in overrides if not o.startswith("--")]
    if bad:
        parser.error(f"unrecognised arguments: {' '.join(bad)}")
    regimes = [REGIMES[s] for s in args.shots] + (["1seq"] if args.sequence else [])
    configs = {r: _config_for(args.config, r) for r in regimes}  # fail before any training
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    csv_path, md_path = out / "results.csv", out / "results.md"
    rows = _read_rows(csv_path)
    key = " ".join(overrides)
    other = sorted({r.get("overrides", "") for r in rows} - {key})
    if other:  # a table mixes runs of one setting only: the resume is keyed on the overrides too
        parser.error(
            f"{csv_path} holds runs made with other overrides ({other[0]!r}, this run: {key!r}); "
            "pass another --out for these settings"
        )
    for regime in regimes:
        for seed in args.seeds:
            if any(r["regime"] == regime and r["seed"] == str(seed) for r in rows):
                print(f"[fewshot] {regime} seed {seed}: done already, skipped (same overrides)")
                continue
            print(f"[fewshot] {regime} seed {seed}: {configs[regime]}")
            rows.append(_run_one(configs[regime], regime, seed, out, overrides))
            _write_rows(csv_path, rows)
            atomic_write(md_path, lambda f: f.write(summarize(rows).encode()))
    print(summarize(rows))
    print(f"[fewshot] wrote {csv_path} and {md_path}")
    return 0
