"""The ``oasis-dc`` console script: one command a module of :mod:`lightning_app.commands`, dispatched here."""

from __future__ import annotations

import importlib
import sys
import warnings
from collections.abc import Callable

from lightning_app.commands._args import one_line
from lightning_app.commands._process import prepare_process, warn_in_one_line


def _command(module: str, function: str, *prefix: str) -> Callable[[list[str]], int]:
    """The entry of a command: ``lightning_app.commands.<module>.<function>``, imported only when the command runs.

    So that ``oasis-dc <command> --help`` imports that command alone, and none of them imports torch before it must.
    """

    def run(argv: list[str]) -> int:
        entry = getattr(importlib.import_module(f"lightning_app.commands.{module}"), function)
        return entry([*prefix, *argv])

    return run


_ENTRIES = {
    "evaluate": ("evaluate", "evaluate_main"),
    "complete": ("complete", "complete_main"),
    "fewshot": ("fewshot", "fewshot_main"),
    "fit": ("train", "lightning_main", "fit"),
    "validate": ("train", "lightning_main", "validate"),
    "test": ("train", "lightning_main", "test"),
    "predict": ("train", "lightning_main", "predict"),
    "demo": ("demo", "main"),
    "convert-weights": ("convert_weights", "convert_weights_main"),
    "precompute-mde": ("precompute_mde", "precompute_mde_main"),
}
"""Each command's module in :mod:`lightning_app.commands`, its entry function, and the arguments put before argv."""

_HELP = {
    "evaluate": "score every method (baselines, prior, checkpoints) on a DepthFolder",
    "complete": "complete one frame (training-free, or with --checkpoint); writes a 16-bit PNG",
    "fewshot": "run the few-shot protocol over regimes and seeds; writes results.csv and results.md",
    "fit": "train on a dataset or a few-shot subset (LightningCLI; --config NAME|FILE)",
    "validate": "score a model on the validation split (LightningCLI)",
    "test": "score a model on the test split (LightningCLI)",
    "predict": "write depth maps for the predict split (LightningCLI)",
    "demo": "the whole method on generated scenes: prior, few-shot fine-tuning, table and figure",
    "convert-weights": "check a Depth Anything V2 checkpoint and rewrite it as .safetensors",
    "precompute-mde": "write the Depth Anything V2 maps of a folder of images (resumable)",
}

_COMMANDS = {name: (_command(*_ENTRIES[name]), text) for name, text in _HELP.items()}


_USER_ERRORS = (ValueError, TypeError, FileNotFoundError, FileExistsError, IsADirectoryError, NotADirectoryError,
                PermissionError)  # fmt: skip
"""What a user's input can raise (the package's errors name the argument or file): one line, exit status 2."""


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


def _overview() -> str:
    """``oasis-dc --help``: one line per command."""
    width = max(map(len, _COMMANDS))
    lines = ["usage: oasis-dc <command> [options]   (oasis-dc <command> --help: its options; --version; --debug)", "",
             "Few-shot depth completion with OASIS-DC. Commands:"]  # fmt: skip
    lines += [f"  {name:<{width}}  {text}" for name, (_, text) in _COMMANDS.items()]
    return "\n".join(lines)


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
        prepare_process()
    if debug:
        return _COMMANDS[command][0](rest)
    with warnings.catch_warnings():  # restored on return: a caller's (or a test's) own handling is kept
        warnings.showwarning = warn_in_one_line(command)
        try:
            return _COMMANDS[command][0](rest)
        except Exception as err:
            users = _is_user_exception(err)  # Lightning's MisconfigurationException or a full disk
            if isinstance(err, ImportError):
                if not _names_an_extra(err):
                    raise  # a bug keeps its traceback
            elif not isinstance(err, _USER_ERRORS) and not users:
                raise
            line = one_line(err, command)
            if users and not isinstance(err, OSError):  # a --trainer.* value Lightning refused
                line = _trainer_options(line, command)
            print(f"oasis-dc {command}: error: {line} (--debug shows the traceback)", file=sys.stderr)
            return 2


if __name__ == "__main__":
    raise SystemExit(main())
