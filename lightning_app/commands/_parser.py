"""The argument parser of ``oasis-dc fit | validate | test | predict`` and the bundled configs it reads by name."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from lightning.pytorch.cli import LightningArgumentParser

from lightning_app.commands._args import CONFIG_DIR
from lightning_app.commands._help import PlainHelpFormatter
from lightning_app.commands._parse_errors import one_line_parse_error

__all__ = ["LightningCommandParser", "resolve_config", "resolve_configs"]


class LightningCommandParser(LightningArgumentParser):
    """Lightning's argument parser with plain-text help and one-line usage errors, for the commands of ``oasis-dc``.

    LightningCLI builds the main parser and each subcommand's parser of this class (its ``parser_class``). A parse
    error prints ``oasis-dc <command>: error: <what> (oasis-dc <command> --help lists the options)`` on one line
    (:func:`~lightning_app.commands._parse_errors.one_line_parse_error`) and exits with status 2; with
    ``exit_on_error=False`` it raises ``jsonargparse.ArgumentError`` with that line. The parsers that jsonargparse
    builds for itself (the ``--*.help CLASS`` screens, as ``type(parser)(description=...)``) are of this class too, so
    they show docstrings as plain text; without ``argv`` they report errors as jsonargparse does.

    Args:
        *args: jsonargparse's positional arguments.
        command: the subcommand this parser reads (``"fit"``, ...), ``None`` for the main parser.
        argv: the options being parsed (a config among them names the chosen dataset in a message).
        formatter_class: the help formatter (:class:`~lightning_app.commands._help.PlainHelpFormatter`).
        **kwargs: jsonargparse's keyword arguments.

    """

    def __init__(
        self,
        *args: Any,
        command: str | None = None,
        argv: Sequence[str] | None = None,
        formatter_class: type = PlainHelpFormatter,
        **kwargs: Any,
    ) -> None:
        super().__init__(*args, formatter_class=formatter_class, **kwargs)
        self.command = command
        self.argv = None if argv is None else [str(a) for a in argv]

    def error(self, message: str, ex: Exception | None = None):  # type: ignore[override]
        """Report ``message`` in one line and exit with status 2 (raise it with ``exit_on_error=False``)."""
        if self.argv is None:  # a parser jsonargparse builds for itself
            return super().error(message, ex)
        text = one_line_parse_error(message, self.argv, self)
        if not self.exit_on_error:
            return super().error(text, ex)
        prog = self.prog.replace(" [options]", "")
        sys.stderr.write(f"{prog}: error: {text} ({prog} --help lists the options)\n")
        self.exit(2)


def resolve_config(value: str) -> str:
    """A config path as given, or the name of a bundled config (``kitti_1shot`` -> ``configs/kitti_1shot.yaml``).

    Raises:
        FileNotFoundError: if ``value`` is neither a file nor a bundled config; the message lists the bundled ones.

    """
    path = Path(value)
    if path.exists():
        return str(path)
    bundled = CONFIG_DIR / (value if value.endswith((".yaml", ".yml")) else f"{value}.yaml")
    if bundled.exists():
        return str(bundled)
    names = sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))
    raise FileNotFoundError(f"config {value!r} is neither a file nor a bundled config; bundled: {', '.join(names)}.")


def resolve_configs(argv: Sequence[str]) -> list[str]:
    """``argv`` with the value of every ``--config``/``-c`` resolved by :func:`resolve_config`."""
    out, i = [], 0
    while i < len(argv):
        arg = argv[i]
        if arg in ("--config", "-c") and i + 1 < len(argv):
            out += [arg, resolve_config(argv[i + 1])]
            i += 2
            continue
        out.append("--config=" + resolve_config(arg.split("=", 1)[1]) if arg.startswith("--config=") else arg)
        i += 1
    return out
