"""The ``oasis-dc`` console script."""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from pathlib import Path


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


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """``--help`` with ``(default: X)`` after every option that has a default its help does not state already.

    Options without a value to show (``None``, ``False`` of a flag, an empty list, a required option) are left as
    they are, and so is a help text that says ``default`` itself.
    """

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if (
            "default" in text.lower()
            or action.required
            or not action.option_strings
            or default is None
            or default is False
            or default is argparse.SUPPRESS
            or default == []
        ):
            return text
        return f"{text} (default: %(default)s)"


def check_input_file(option: str, path: Path | None, what: str) -> None:
    """Refuse an input ``option`` that names a folder or nothing, before anything heavy runs.

    Args:
        option: the option as the user types it, e.g. ``"--image"``.
        path: its value; ``None`` (not given) passes.
        what: what it should be, e.g. ``"an RGB image file"``.

    Raises:
        IsADirectoryError: if ``path`` is a folder.
        FileNotFoundError: if it does not exist. Both name ``option``, ``what`` and ``path``; ``main`` prints them
            in one line with exit status 2.

    """
    if path is None:
        return
    if path.is_dir():
        raise IsADirectoryError(f"{option}: expected {what}, got the folder {str(path)!r}.")
    if not path.exists():
        raise FileNotFoundError(f"{option}: expected {what}, but {str(path)!r} does not exist.")


def check_output_path(option: str, path: Path, what: str, *, folder: bool = False) -> None:
    """Refuse an output ``option`` that cannot be written, before any work is done.

    A file's ``path`` must not be a folder, a folder's (``folder=True``) not a file, and the nearest existing folder
    above it must be writable as far as the system tells this process (root passes on a read-only file system such
    as ``/proc``: the command itself then names ``option`` when the write fails).

    Args:
        option: the option as the user types it, e.g. ``"--out"``.
        path: its value.
        what: what it should be, e.g. ``"the output PNG's file name"``.
        folder: whether ``path`` is a folder (created if missing) rather than a file.

    Raises:
        IsADirectoryError: for a file's ``path`` that is a folder.
        NotADirectoryError: for a folder's ``path`` that is a file, or a file above ``path``.
        PermissionError: for a folder above ``path`` that this process cannot write. Each names ``option`` and
            ``path``; ``main`` prints them in one line with exit status 2.

    """
    if folder and path.exists() and not path.is_dir():
        raise NotADirectoryError(f"{option}: expected {what}, got the file {str(path)!r}.")
    if not folder and path.is_dir():
        raise IsADirectoryError(f"{option}: expected {what}, got the folder {str(path)!r} (name a file in it).")
    ancestor = path if folder else path.parent
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise NotADirectoryError(f"{option}: cannot write {str(path)!r}: {str(ancestor)!r} is a file, not a folder.")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise PermissionError(f"{option}: cannot write {str(path)!r}: the folder {str(ancestor)!r} is not writable.")


_OPTION_NAMES = {"kind": "--kind", "encoder": "--encoder", "max_depth": "--max-depth"}
"""The library's argument names that the commands with Depth Anything weights take as options."""

_MAP_COMMANDS = ("complete", "evaluate", "convert-weights", "precompute-mde")
"""The commands whose messages :func:`cli_names` rewrites (those that load Depth Anything weights)."""

_NO_GUIDE = "use oasis_modules.baselines.laplace_fill for a completion without a guide"
"""The library's advice for a constant relative map (``oasis_modules.alignment``), in Python terms."""

_NO_GUIDE_CLI = {
    "complete": "use --method laplace for a completion without a monocular map",
    "evaluate": "its Laplace interpolation row needs no map; --on-error skip leaves such frames out",
}


def cli_names(text: str, command: str | None = None) -> str:
    """``text`` with the library's argument names written as the options of ``oasis-dc <command>``.

    The loader of Depth Anything weights (:mod:`oasis_modules.mde`) names its Python arguments (``kind='metric'``,
    ``encoder='vits'``, ``max_depth=20``, ``encoder=None`` to detect it); the commands take them as ``--kind metric``,
    ``--encoder vits``, ``--max-depth 20`` (and omit ``--encoder`` to detect it). The advice for a constant relative
    map (``oasis_modules.baselines.laplace_fill``) becomes the command's own (``--method laplace``). Other commands'
    text is returned as it is.

    Args:
        text: a message of the library.
        command: the ``oasis-dc`` command it is printed by; ``None`` maps as ``complete`` does.

    Examples:
        >>> cli_names("pass kind='metric' with max_depth=20.0, or encoder=None to detect it", "complete")
        'pass --kind metric with --max-depth 20.0, or omit --encoder to detect it'

    """
    import re

    if command is not None and command not in _MAP_COMMANDS:
        return text
    text = text.replace(_NO_GUIDE, _NO_GUIDE_CLI.get(command or "complete", _NO_GUIDE))
    text = re.sub(r"\bencoder=None\b", "omit --encoder", text)
    names = "|".join(_OPTION_NAMES)
    text = re.sub(rf"\b({names})=('?)([^\s,;:()']+)\2", lambda m: f"{_OPTION_NAMES[m.group(1)]} {m.group(3)}", text)
    return re.sub(rf"(?<![\w-])({names})\b", lambda m: _OPTION_NAMES[m.group(1)], text)


def _one_line(err: BaseException | warnings.WarningMessage | Warning | str, command: str | None = None) -> str:
    text = " ".join(str(err).split()) or type(err).__name__
    text = cli_names(text, command) if command is not None else text
    return text if len(text) <= 600 else text[:597] + "..."


def _names_an_extra(err: ImportError) -> bool:
    """Whether ``err`` is the user's set-up rather than a bug: one line and exit status 2.

    That is a :class:`~oasis_modules.mde.MissingDependencyError` (the package raises it for a missing optional
    dependency, the ``nyu`` extra's h5py and scipy, or a kornia without the DINOv2 it builds on; its message says what
    to install), found without importing the package: if the error is one, its module is loaded. Any other
    ``ImportError`` keeps its traceback.
    """
    errors = sys.modules.get("oasis_modules.mde.errors")
    return errors is not None and isinstance(err, errors.MissingDependencyError)


_FULL_DISK = ("ENOSPC", "EDQUOT")
"""The ``errno`` names of an :class:`OSError` that is the user's disk or quota, not a bug: one line, exit status 2."""


def _is_user_exception(err: BaseException) -> bool:
    """Whether ``err``, outside ``_USER_ERRORS``, is still the user's doing: one line and exit status 2.

    That is Lightning's ``MisconfigurationException`` (``lightning.fabric`` or ``lightning.pytorch``: a ``--trainer.*``
    value it refuses), recognised by its class name and module in the MRO so that lightning is not imported for it,
    and an :class:`OSError` for a full disk or an exceeded quota (``ENOSPC``, ``EDQUOT``).

    Examples:
        >>> import errno
        >>> _is_user_exception(OSError(errno.ENOSPC, "No space left on device"))
        True
        >>> _is_user_exception(RuntimeError("a bug"))
        False

    """
    import errno

    if isinstance(err, OSError):
        codes = {getattr(errno, name) for name in _FULL_DISK if hasattr(errno, name)}
        return err.errno in codes
    packages = ("lightning", "pytorch_lightning", "lightning_fabric")
    mro = type(err).__mro__
    return any(cls.__name__ == "MisconfigurationException" and cls.__module__.split(".")[0] in packages for cls in mro)


_TRAINER_COMMANDS = ("fit", "validate", "test", "predict", "fewshot")
"""The commands whose ``--trainer.*`` options Lightning's messages name as its ``Trainer`` arguments."""


def _trainer_options(text: str, command: str) -> str:
    """``text`` (a Lightning message) with the ``Trainer`` arguments it quotes written as ``--trainer.<name>``.

    Lightning quotes ``max_steps`` in backticks; ``oasis-dc fit`` takes it as ``--trainer.max_steps``. The
    names are those of the ``Trainer`` already imported by the command (nothing is imported here).
    """
    import inspect
    import re

    module = sys.modules.get("lightning.pytorch")
    if command not in _TRAINER_COMMANDS or module is None:
        return text
    names = set(inspect.signature(module.Trainer.__init__).parameters) - {"self"}
    return re.sub(r"`(\w+)`", lambda m: f"--trainer.{m.group(1)}" if m.group(1) in names else m.group(0), text)


def _warn_in_one_line(command: str):
    """A ``warnings.showwarning`` that prints ``oasis-dc <command>: warning: <message>`` in one line on stderr.

    Python's form (``file.py:270: UserWarning: ...`` and the source line) names the package's code, not what the
    user typed; the message is rewritten with the command's option names (:func:`cli_names`).
    """

    def show(message, category, filename, lineno, file=None, line=None) -> None:
        print(f"oasis-dc {command}: warning: {_one_line(message, command)}", file=file or sys.stderr)

    return show


def _asks_for_help(argv: list[str]) -> bool:
    """Whether a command's arguments ask for its help (``-h``/``--help``), so that nothing heavy runs before it."""
    return any(a in ("-h", "--help") for a in argv)


def _version() -> str:
    """The installed distribution's version (no import of the package, hence of torch); the source's without one."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("oasis-dc")
    except PackageNotFoundError:  # run from a source tree that was never installed
        from oasis_modules import __version__

        return __version__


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
    traceback instead. So does a dependency missing or unusable, whose message says what to install (a
    :class:`~oasis_modules.mde.MissingDependencyError`: the ``nyu`` extra, h5py and scipy, for NYUv2, or a kornia
    without the DINOv2 that Depth Anything V2 is built on), a ``--trainer.*`` value that Lightning refuses (its
    ``MisconfigurationException``) and a full disk or quota (``ENOSPC``, ``EDQUOT``). Anything else is a bug and keeps
    its traceback. A warning
    prints as one ``oasis-dc <command>: warning: ...`` line, not in Python's ``file.py:N: UserWarning`` form; the
    library's argument names in messages of the commands that load Depth Anything weights are written as their
    options (:func:`cli_names`). ``--version`` and ``<command> --help`` import neither torch nor the package.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    argv = [a for a in argv if a != "--debug"]
    if not argv or argv[0] in ("-h", "--help"):
        print(_overview())
        return 0 if argv else 2
    if argv[0] == "--version":
        print(f"oasis-dc {_version()}")
        return 0
    if argv[0] not in _COMMANDS:
        import difflib

        close = difflib.get_close_matches(argv[0], list(_COMMANDS), n=1)
        hint = f"did you mean `oasis-dc {close[0]}`? " if close else ""
        print(f"oasis-dc: error: unknown command {argv[0]!r}; {hint}`oasis-dc --help` lists the commands, "
              "`oasis-dc <command> --help` their options (e.g. `oasis-dc fit --help`)", file=sys.stderr)  # fmt: skip
        return 2

    command, rest = argv[0], argv[1:]
    if not _asks_for_help(rest):  # --help prints before torch is imported: these settings import it
        # large CPU temporaries reuse freed memory instead of page-faulting in new memory (OASIS_DC_MALLOC=default: off)
        from oasis_modules.allocator import _apply_from_environment

        _apply_from_environment()
        _choose_threads()
    _one_line_usage_errors(command)
    if debug:
        return _COMMANDS[command][0](rest)
    with warnings.catch_warnings():  # restored on return: a caller's (or a test's) own handling is kept
        warnings.showwarning = _warn_in_one_line(command)
        try:
            return _COMMANDS[command][0](rest)
        except Exception as err:
            users = _is_user_exception(err)  # Lightning's MisconfigurationException or a full disk
            if isinstance(err, ImportError):
                if not _names_an_extra(err):
                    raise  # a bug keeps its traceback
            elif not isinstance(err, _USER_ERRORS) and not users:
                raise
            line = _one_line(err, command)
            if users and not isinstance(err, OSError):  # a --trainer.* value Lightning refused
                line = _trainer_options(line, command)
            print(f"oasis-dc {command}: error: {line} (--debug shows the traceback)", file=sys.stderr)
            return 2


if __name__ == "__main__":
    raise SystemExit(main())
