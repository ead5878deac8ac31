"""The ``oasis-dc`` console script."""

from __future__ import annotations

import argparse
import sys


def _demo(argv: list[str]) -> int:
    from lightning_app.demo import main as demo_main

    return demo_main(argv)


def _convert_weights(argv: list[str]) -> int:
    from lightning_app.mde_commands import convert_weights_main

    return convert_weights_main(argv)


def _precompute_mde(argv: list[str]) -> int:
    from lightning_app.mde_commands import precompute_mde_main

    return precompute_mde_main(argv)


def _lightning(command: str):
    def run(argv: list[str]) -> int:
        from lightning_app.train_cli import lightning_main

        return lightning_main([command, *argv])

    return run


def _fewshot(argv: list[str]) -> int:
    from lightning_app.fewshot import fewshot_main

    return fewshot_main(argv)


def _complete(argv: list[str]) -> int:
    from lightning_app.complete import complete_main

    return complete_main(argv)


def _evaluate(argv: list[str]) -> int:
    from lightning_app.evaluate import evaluate_main

    return evaluate_main(argv)


_COMMANDS = {
    "evaluate": (_evaluate, "score every method (baselines, prior, checkpoints) on a DepthFolder"),
    "complete": (_complete, "complete one frame (training-free, or with --checkpoint); writes a 16-bit PNG"),
    "fewshot": (_fewshot, "run the few-shot protocol over regimes and seeds; writes results.csv and results.md"),
    "fit": (_lightning("fit"), "train on a dataset or a few-shot subset (LightningCLI; --config NAME|FILE)"),
    "validate": (_lightning("validate"), "score a model on the validation split (LightningCLI)"),
    "test": (_lightning("test"), "score a model on the test split (LightningCLI)"),
    "predict": (_lightning("predict"), "write depth maps for the predict split (LightningCLI)"),
    "demo": (_demo, "the whole method on generated scenes: prior, few-shot fine-tuning, table and figure"),
    "convert-weights": (_convert_weights, "check a Depth Anything V2 checkpoint and rewrite it as .safetensors"),
    "precompute-mde": (_precompute_mde, "write the Depth Anything V2 maps of a folder of images (resumable)"),
}


_USER_ERRORS = (ValueError, TypeError, FileNotFoundError, FileExistsError, IsADirectoryError, NotADirectoryError,
                PermissionError)  # fmt: skip
"""What a user's input can raise (the package's errors name the argument or file): one line, exit status 2."""


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split()) or type(err).__name__
    return text if len(text) <= 600 else text[:597] + "..."


def _choose_threads() -> None:
    """One torch thread unless ``OMP_NUM_THREADS`` says otherwise.

    The model's kernels are small (a 0.2M-parameter network on crops): on a 2-core machine two threads gained little
    when idle and were 16x slower when anything else ran (OpenMP threads spin-wait for each other: the 1-shot phase
    of the demo took 894 s with two threads, 56 s with one, on a loaded machine). Set ``OMP_NUM_THREADS`` to use more.
    """
    import os

    if "OMP_NUM_THREADS" not in os.environ:
        import torch

        torch.set_num_threads(1)


def _overview() -> str:
    """``oasis-dc --help``: one line per command."""
    width = max(map(len, _COMMANDS))
    lines = ["usage: oasis-dc <command> [options]   (oasis-dc <command> --help: its options; --version; --debug)", "",
             "Few-shot depth completion with OASIS-DC. Commands:"]  # fmt: skip
    lines += [f"  {name:<{width}}  {text}" for name, (_, text) in _COMMANDS.items()]
    return "\n".join(lines)


def _one_line_usage_errors(command: str) -> None:
    """Make every argparse parser of this process report a bad option in one line (not the usage block)."""

    def error(self: argparse.ArgumentParser, message: str) -> None:
        self.exit(2, f"oasis-dc {command}: error: {message} (oasis-dc {command} --help lists the options)\n")

    argparse.ArgumentParser.error = error  # type: ignore[method-assign]


def main(argv: list[str] | None = None) -> int:
    """Dispatch ``oasis-dc <command> [options]``.

    A user error (a bad option value, a missing or malformed file: the exceptions of ``_USER_ERRORS``) prints one
    line, ``oasis-dc <command>: error: <what>``, and exits with status 2; ``--debug`` anywhere on the line shows the
    traceback instead. Anything else is a bug and keeps its traceback.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    argv = [a for a in argv if a != "--debug"]
    if not argv or argv[0] in ("-h", "--help"):
        print(_overview())
        return 0 if argv else 2
    if argv[0] == "--version":
        from oasis_modules import __version__

        print(f"oasis-dc {__version__}")
        return 0
    if argv[0] not in _COMMANDS:
        import difflib

        close = difflib.get_close_matches(argv[0], list(_COMMANDS), n=1)
        hint = f"did you mean `oasis-dc {close[0]}`? " if close else ""
        print(f"oasis-dc: error: unknown command {argv[0]!r}; {hint}`oasis-dc --help` lists the commands, "
              "`oasis-dc <command> --help` their options (e.g. `oasis-dc fit --help`)", file=sys.stderr)  # fmt: skip
        return 2

    command, rest = argv[0], argv[1:]
    # large CPU temporaries reuse freed memory instead of page-faulting in new memory (OASIS_DC_MALLOC=default: off)
    from oasis_modules.allocator import _apply_from_environment

    _apply_from_environment()
    _choose_threads()
    _one_line_usage_errors(command)
    if debug:
        return _COMMANDS[command][0](rest)
    try:
        return _COMMANDS[command][0](rest)
    except _USER_ERRORS as err:
        print(f"oasis-dc {command}: error: {_one_line(err)} (--debug shows the traceback)", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
