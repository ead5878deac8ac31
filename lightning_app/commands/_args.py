"""Argument helpers shared by the ``oasis-dc`` commands: the parser, the help, file checks and one-line messages.

Every command builds its parser as :class:`CommandParser` (a bad option is one line, exit status 2) with
:class:`DefaultsHelpFormatter`; inputs and outputs are checked before anything heavy runs
(:func:`check_input_file`, :func:`check_output_path`); messages are one line, in the options' names
(:func:`one_line`, :func:`cli_names`). Nothing here imports torch or the package: ``--help`` stays fast.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import warnings
from pathlib import Path

__all__ = [
    "CONFIG_DIR",
    "MDE_ENCODERS",
    "MDE_KINDS",
    "CommandParser",
    "DefaultsHelpFormatter",
    "check_input_file",
    "check_output_path",
    "cli_names",
    "fail",
    "mde_input_errors",
    "torch_device",
    "one_line",
]

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"
"""The bundled YAML configs (``oasis-dc fit --config kitti_10shot``, ``oasis-dc fewshot --config kitti``)."""

MDE_KINDS = ("relative", "metric")  # oasis_modules.mde.KINDS, without importing torch to build the parser
MDE_ENCODERS = ("vits", "vitb", "vitl", "vitg")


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


class CommandParser(argparse.ArgumentParser):
    """An ``argparse`` parser whose usage errors are one line: ``oasis-dc <command>: error: <what> (... --help ...)``.

    argparse prints the whole usage block before the error; a command of ``oasis-dc`` prints one line that names the
    option, and exits with status 2 as argparse does. Give ``prog`` as ``"oasis-dc <command>"``.

    Examples:
        >>> p = CommandParser(prog="oasis-dc demo", exit_on_error=False)
        >>> _ = p.add_argument("--seeds", type=int)
        >>> p.parse_args(["--seeds", "2"]).seeds
        2

    """

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} ({self.prog} --help lists the options)\n")


def mde_input_errors() -> tuple[type[BaseException], ...]:
    """What a user's input to the Depth Anything commands can raise: a bad checkpoint, a missing file, a bad value."""
    from oasis_modules.mde import CheckpointError

    return (CheckpointError, FileNotFoundError, FileExistsError, ValueError, OSError)


def torch_device(option: str, value: str):
    """The ``torch.device`` of an option, refused in one line where this process cannot compute on it.

    Args:
        option: the option as the user types it (``"--device"``).
        value: its value: ``cpu``, ``cuda``, ``cuda:1``, ``mps``, ...

    Returns:
        The ``torch.device``.

    Raises:
        ValueError: for a name torch does not know, the ``meta`` device (it holds no data), or a device this torch
            build or machine does not have (CUDA without a GPU, MPS off Apple silicon); the message names the option.

    """
    import torch

    try:
        device = torch.device(value)
    except (RuntimeError, TypeError):
        raise ValueError(f"{option} {value!r} is not a torch device (cpu, cuda, cuda:1, mps, ...).") from None
    if device.type == "meta":
        raise ValueError(f"{option} meta holds no data (shapes only): give a device that computes, e.g. cpu or cuda.")
    if device.type == "cpu":
        return device
    backend = getattr(torch.backends, device.type, None) if device.type == "mps" else getattr(torch, device.type, None)
    available = getattr(backend, "is_available", None)
    if available is None or not available():
        raise ValueError(f"{option} {value} asks for {device.type.upper()}, but this torch sees no such device.")
    count = getattr(backend, "device_count", None)
    if device.index is not None and count is not None and device.index >= count():
        raise ValueError(f"{option} {value}: this machine has {count()} {device.type.upper()} device(s).")
    return device


def fail(prog: str, err: BaseException | str) -> int:
    """Print ``err`` as one ``<prog>: error: ...`` line on stderr; return 2, the status of a user error.

    The library's argument names (``kind='metric'``, ``max_depth``) are written as the options (``--kind metric``,
    ``--max-depth``): :func:`cli_names`.
    """
    print(f"{prog}: error: {one_line(err, prog.split()[-1])}", file=sys.stderr)
    return 2


def check_input_file(option: str, path: Path | None, what: str) -> None:
    """Refuse an input ``option`` that names a folder or nothing, before anything heavy runs.

    Args:
        option: the option as the user types it, e.g. ``"--image"``.
        path: its value; ``None`` (not given) passes.
        what: what it should be, e.g. ``"an RGB image file"``.

    Raises:
        IsADirectoryError: if ``path`` is a folder.
        FileNotFoundError: if it does not exist (a dangling link says so).
        ValueError: if it is no regular file (a FIFO, a device). Each names ``option``, ``what`` and ``path``; ``main``
            prints them in one line with exit status 2.

    """
    if path is None:
        return
    if path.is_dir():
        raise IsADirectoryError(f"{option}: expected {what}, got the folder {str(path)!r}.")
    if not path.exists():
        dangling = " (a link to a file that does not exist)" if path.is_symlink() else ""
        raise FileNotFoundError(f"{option}: expected {what}, but {str(path)!r} does not exist{dangling}.")
    if not path.is_file():  # a FIFO, a socket, a device such as /dev/zero (or a link to one): reading may never end
        raise ValueError(f"{option}: expected {what}, but {str(path)!r} is not a regular file (a pipe or a device).")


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
    if command is not None and command not in _MAP_COMMANDS:
        return text
    text = text.replace(_NO_GUIDE, _NO_GUIDE_CLI.get(command or "complete", _NO_GUIDE))
    text = re.sub(r"\bencoder=None\b", "omit --encoder", text)
    names = "|".join(_OPTION_NAMES)
    text = re.sub(rf"\b({names})=('?)([^\s,;:()']+)\2", lambda m: f"{_OPTION_NAMES[m.group(1)]} {m.group(3)}", text)
    return re.sub(rf"(?<![\w-])({names})\b", lambda m: _OPTION_NAMES[m.group(1)], text)


def one_line(err: BaseException | warnings.WarningMessage | Warning | str, command: str | None = None) -> str:
    text = " ".join(str(err).split()) or type(err).__name__
    text = cli_names(text, command) if command is not None else text
    return text if len(text) <= 600 else text[:597] + "..."
