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
import re
from pathlib import Path

from lightning_app.commands._args import CONFIG_DIR, CommandParser

# Nothing here imports torch or Lightning at module level (``oasis-dc fewshot --help`` stays fast): the runs import
# lightning_app.commands.train, lightning_app.module and .datamodule inside the functions that need them.

__all__ = ["REGIMES", "build_parser", "fewshot_main", "normalise_overrides", "overrides_key", "summarize"]

REGIMES = {"1": "1shot", "10": "10shot", "100": "100shot", "seq": "1seq"}
_LABELS = {"1shot": "1-shot", "10shot": "10-shot", "100shot": "100-shot", "1seq": "1-sequence"}
_COLUMNS = [("test/rmse_mm", "RMSE [mm]"), ("test/mae_mm", "MAE [mm]"), ("test/irmse_1km", "iRMSE [1/km]"),
            ("test/imae_1km", "iMAE [1/km]")]  # fmt: skip
_FIT_HELP = "`oasis-dc fit --help` lists the options that pass through"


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


def _atomic_text(path: Path, text: str) -> None:
    from lightning_app.writer import atomic_write

    atomic_write(path, lambda f: f.write(text.encode()))


def _write_rows(path: Path, rows: list[dict[str, str]]) -> None:
    fields = sorted({k for r in rows for k in r}, key=lambda k: (k not in ("regime", "seed", "checkpoint"), k))
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=fields)
    writer.writeheader()
    writer.writerows(rows)
    _atomic_text(path, buf.getvalue())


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


def normalise_overrides(tokens: list[str]) -> list[str]:
    """The pass-through options as ``--key=value``, from either form (``--data.root /data/kitti``, ``--data.root=``).

    Every option of ``oasis-dc fit`` but the ones that print and exit (``--print_config``, ``--*.help``: refused)
    takes a value, its booleans too (``--trainer.enable_progress_bar=false``), so a token that does not start with
    ``--`` is the value of the option before it; an option without ``=`` before another option (or last) is kept as it
    is, for ``oasis-dc fit`` to judge.

    Args:
        tokens: what the ``fewshot`` parser left, in order.

    Raises:
        ValueError: for a value that follows no option, naming it, or for ``--print_config`` or a ``.help``.

    Examples:
        >>> normalise_overrides(["--data.root", "/data/kitti", "--trainer.max_steps=2", "--model.lr", "-1e-3"])
        ['--data.root=/data/kitti', '--trainer.max_steps=2', '--model.lr=-1e-3']

    """
    out: list[str] = []
    i = 0
    while i < len(tokens):
        token = tokens[i]
        if not token.startswith("--") or token == "--":
            raise ValueError(
                f"unrecognised argument {token!r}: expected a pass-through option, --section.key=value or "
                "--section.key value (e.g. --data.root /data/kitti), or an option of `oasis-dc fewshot --help`."
            )
        name = token.partition("=")[0]
        if name == "--print_config" or name.endswith(".help"):  # print and exit: `fit`'s business, not a protocol's
            raise ValueError(
                f"{name} does not pass through to the runs of `oasis-dc fewshot` (expected --section.key=value "
                f"options); ask `oasis-dc fit --config <family>_<regime> ... {name}` instead."
            )
        value = tokens[i + 1] if i + 1 < len(tokens) else None
        if "=" in token or value is None or value.startswith("--"):
            out.append(token)
            i += 1
        else:
            out.append(f"{token}={value}")
            i += 2
    return out


def _option_name(option: str) -> str:
    """``--trainer.callbacks+=X`` -> ``trainer.callbacks``."""
    return option.partition("=")[0].removeprefix("--").removesuffix("+")


def _depend(a: str, b: str) -> bool:
    """Whether the order of two options with these names matters (the same key, one inside the other, a config)."""
    if {a, b} & {"config", "c", "print_config"}:
        return True
    return a == b or a.startswith(b + ".") or b.startswith(a + ".")


def overrides_key(overrides: list[str]) -> str:
    """The resume key of normalised pass-through options: the same options in another order give the same key.

    Options on unrelated keys commute (``--model.lr=1 --trainer.max_steps=9`` and the reverse are one setting); the
    order of options on one key, or on a key and one inside it (``--data.dataset_args={...}`` then
    ``--data.dataset_args.height=3``), is kept, as it changes what ``oasis-dc fit`` gets. The key is the
    lexicographically first order that keeps those.

    Examples:
        >>> overrides_key(["--trainer.max_steps=9", "--model.lr=2", "--model.lr=1"])
        '--model.lr=2 --model.lr=1 --trainer.max_steps=9'

    """
    names = [_option_name(o) for o in overrides]
    before = [{j for j in range(i) if _depend(names[i], names[j])} for i in range(len(overrides))]
    order: list[int] = []
    while len(order) < len(overrides):
        ready = [i for i in range(len(overrides)) if i not in order and before[i] <= set(order)]
        order.append(min(ready, key=lambda i: (overrides[i], i)))
    return " ".join(overrides[i] for i in order)


def _stored_key(text: str) -> str:
    """The resume key of a row's ``overrides`` (older rows hold the options in the order they were given)."""
    return overrides_key(re.split(r" (?=--)", text.strip())) if text.strip() else ""


def _check_overrides(configs: dict[str, Path], overrides: list[str]) -> None:
    """Parse every regime's config with the pass-through options as ``oasis-dc fit`` will, before the first run.

    The dataset's paths are checked in the same parse (``--data.root``, ``--data.relative``, ...), so a missing one
    is refused before any folder of the protocol (``<out>/<regime>/seed<N>/lightning_logs``) is made; only a regime
    that fails is parsed again, to tell a bad option (and which one) from a missing path.

    Raises:
        ValueError: naming the option (or the config) that ``oasis-dc fit`` refuses, and why, in one line.
        FileNotFoundError: naming the path option (``--data.root``) whose file or folder is missing, in one line.

    """
    from lightning_app.commands.train import fit_options_error

    for regime, config in configs.items():
        base = ["--config", str(config)]
        with_paths = fit_options_error([*base, *overrides], paths=True)
        if with_paths is None:  # one parse per regime when all is well
            continue
        message = fit_options_error([*base, *overrides])  # without the paths: is it an option, or a path?
        if message is None:
            raise FileNotFoundError(f"{with_paths.rstrip('.')} (regime {regime}, config {str(config)!r}).")
        alone = fit_options_error(base)
        if alone is not None:
            raise ValueError(f"config {str(config)!r} (regime {regime}): {alone}")
        bad = [o for o in overrides if fit_options_error([*base, o]) is not None]
        which = f"option {bad[0]}" if len(bad) == 1 else f"options {' '.join(bad or overrides)}"
        raise ValueError(f"pass-through {which} (regime {regime}): {message.rstrip('.')}; {_FIT_HELP}.")


def _run_one(config: Path, regime: str, seed: int, out: Path, overrides: list[str]) -> dict[str, str]:
    from lightning_app.commands._quiet import quiet_lightning
    from lightning_app.commands.train import OASISCLI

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
    with quiet_lightning(None):
        cli = OASISCLI(args=args, run=False)
        cli.trainer.fit(cli.model, cli.datamodule)
        ckpt = cli.trainer.checkpoint_callback
        chosen = (ckpt.best_model_path or ckpt.last_model_path) if ckpt is not None else ""
        results = cli.trainer.test(cli.model, cli.datamodule, ckpt_path=chosen or None, verbose=False)
    row = {"regime": regime, "seed": str(seed), "overrides": overrides_key(overrides), "checkpoint": chosen}
    for key, value in (results[0] if results else {}).items():
        row[key] = f"{float(value):.6g}"
    return row


_SEED_LIMIT = 2**32
"""Seeds are numpy's: non-negative integers below ``2**32``."""


def _seed(text: str) -> int:
    """One ``--seeds`` value: a non-negative integer below ``2**32`` (numpy's seed range), checked at parse time.

    Raises:
        argparse.ArgumentTypeError: otherwise; argparse prints it in one line naming ``--seeds``, exit status 2.

    """
    try:
        seed = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer seed, got {text!r}") from None
    if not 0 <= seed < _SEED_LIMIT:
        raise argparse.ArgumentTypeError(f"a seed must be an integer from 0 to 2**32 - 1, got {seed}")
    return seed


def build_parser() -> argparse.ArgumentParser:
    """The parser of ``oasis-dc fewshot``'s own options (importing neither torch nor Lightning)."""
    parser = CommandParser(
        prog="oasis-dc fewshot",
        description=__doc__.splitlines()[0].replace("``", ""),
        epilog="Further options, --section.key=value or --section.key value (--trainer.max_steps=100, --data.root "
        "/data/kitti, --model.lr=0.001, ...), pass through to every run's `oasis-dc fit`; `oasis-dc fit --help` lists "
        "them. They are checked before the first run, and results.csv keeps the runs of one set of them (in any "
        "order): a rerun with the same ones resumes, other ones need another --out.",
    )
    parser.add_argument("--config", required=True, help="config family prefix, e.g. kitti or path/to/mine")
    parser.add_argument("--seeds", type=_seed, nargs="+", default=[1, 2, 3, 4, 5], help="subset seeds (default 1-5)")
    parser.add_argument(
        "--shots", nargs="+", default=["1", "10", "100"], choices=sorted(REGIMES), help="regimes (default 1 10 100)"
    )
    parser.add_argument("--sequence", action="store_true", help="also run the one-sequence regime")
    parser.add_argument(
        "--out", default="outputs/fewshot", help="output folder (runs, subsets, results; default: %(default)s)"
    )
    return parser


def fewshot_main(argv: list[str]) -> int:
    """Parse the ``fewshot`` options and run the protocol; further ``--section.key[=]value`` go to every run."""
    parser = build_parser()
    args, rest = parser.parse_known_args(argv)
    overrides = normalise_overrides(rest)
    regimes = [REGIMES[s] for s in args.shots] + (["1seq"] if args.sequence else [])
    configs = {r: _config_for(args.config, r) for r in regimes}  # fail before any training
    _check_overrides(configs, overrides)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    csv_path, md_path = out / "results.csv", out / "results.md"
    rows = _read_rows(csv_path)
    key = overrides_key(overrides)
    other = sorted({r.get("overrides", "") for r in rows if _stored_key(r.get("overrides", "")) != key})
    if other:  # a table mixes runs of one setting only: the resume is keyed on the overrides too
        raise ValueError(
            f"--out {str(out)!r}: {csv_path} holds runs made with other overrides ({other[0]!r}, this run: {key!r}); "
            "pass another --out for these settings"
        )
    for regime in regimes:
        for seed in args.seeds:
            if any(r["regime"] == regime and r["seed"] == str(seed) for r in rows):
                print(f"[fewshot] {regime} seed {seed}: done already, skipped (same overrides)", flush=True)
                continue
            print(f"[fewshot] {regime} seed {seed}: {configs[regime]}", flush=True)
            row = _run_one(configs[regime], regime, seed, out, overrides)
            rows.append({**row, "overrides": key})
            _write_rows(csv_path, rows)
            _atomic_text(md_path, summarize(rows))
    print(summarize(rows))
    print(f"[fewshot] wrote {csv_path} and {md_path}")
    return 0
