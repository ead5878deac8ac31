"""The argument parser of ``oasis-dc fit | validate | test | predict`` and the bundled configs it reads by name."""

from __future__ import annotations

import os
import re
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml
from lightning.pytorch.cli import LightningArgumentParser

from lightning_app.commands._args import CONFIG_DIR
from lightning_app.commands._help import PlainHelpFormatter
from lightning_app.commands._parse_errors import one_line_parse_error

__all__ = ["LightningCommandParser", "check_config_files", "extended_configs", "resolve_config", "resolve_configs"]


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


_EXTENDS = re.compile(r"^#\s*extends:\s*(\S+)\s*$")
_MAX_EXTENDS = 8  # a chain of bases longer than this is a loop


def extended_configs(path: str | os.PathLike, chain: tuple[str, ...] = ()) -> list[str]:
    """``path`` preceded by the configs it extends: ``[base, ..., path]``.

    A config extends another with a ``# extends: <file>`` line in the comments that open it (the file relative to
    the config's folder), as the bundled regimes extend their dataset's base (``kitti_10shot.yaml``:
    ``# extends: kitti.yaml``). LightningCLI merges the files given by repeated ``--config`` key by key, the later
    over the earlier, so the regime's keys go over its base.

    Raises:
        FileNotFoundError: if a config extends a file that does not exist (a regime copied without its base).
        ValueError: if the configs extend each other in a loop.

    """
    text = os.fspath(path)
    if text in chain or len(chain) >= _MAX_EXTENDS:
        raise ValueError(f"config {text!r} extends itself through {' -> '.join(chain)}: expected a base config.")
    try:
        head = []
        with open(text, encoding="utf-8") as f:
            for line in f:
                if not line.startswith("#"):
                    break
                head.append(line)
    except (OSError, UnicodeDecodeError):
        return [text]  # the parser names a file it cannot read
    bases = [m[1] for m in map(_EXTENDS.match, head) if m]
    if not bases:
        return [text]
    base = Path(text).parent / bases[0]
    if not base.is_file():
        raise FileNotFoundError(
            f"config {text!r} extends {bases[0]!r}, which is not in its folder ({str(base)!r}); copy the base beside "
            "it, or give both: --config <base> --config <this file>."
        )
    return [*extended_configs(base, (*chain, text)), text]


def resolve_configs(argv: Sequence[str]) -> list[str]:
    """``argv`` with each ``--config`` resolved (:func:`resolve_config`) and preceded by the configs it extends.

    ``--config kitti_10shot`` becomes ``--config <configs>/kitti.yaml --config <configs>/kitti_10shot.yaml``
    (:func:`extended_configs`).
    """
    out, i = [], 0
    while i < len(argv):
        arg = argv[i]
        if arg in ("--config", "-c") and i + 1 < len(argv):
            value, i = argv[i + 1], i + 2
        elif arg.startswith("--config="):
            value, i = arg.split("=", 1)[1], i + 1
        else:
            out.append(arg)
            i += 1
            continue
        for path in extended_configs(resolve_config(value)):
            out += ["--config", path]
    return out


class _UniqueKeyLoader(yaml.SafeLoader):
    """YAML's safe loader, refusing a mapping that holds a key twice (YAML itself takes the last one silently)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
        seen: dict[Any, int] = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            line = key_node.start_mark.line + 1
            if key in seen:
                raise ValueError(f"the key {key!r} appears twice in one mapping (lines {seen[key]} and {line})")
            seen[key] = line
        return super().construct_mapping(node, deep=deep)


def _config_values(argv: Sequence[str]) -> list[str]:
    """The values of every ``--config`` / ``-c`` / ``--config=`` in ``argv``."""
    values = [argv[i + 1] for i, a in enumerate(argv[:-1]) if a in ("--config", "-c")]
    return values + [a.split("=", 1)[1] for a in argv if a.startswith("--config=")]


def check_config_files(argv: Sequence[str]) -> None:
    """Refuse a ``--config`` file that holds a key twice in one mapping, or names another config, before it is read.

    jsonargparse (as YAML) keeps the last of two equal keys without a word, so a config with ``max_steps`` twice
    trains with whichever comes last. A ``config:`` key inside a config file is read by jsonargparse, but under a
    LightningCLI subcommand a section of the file (``data:``) replaces the named config's whole section, so its other
    keys fall back to their defaults (``data.dataset: synthetic``) without a word; repeated ``--config`` options
    merge key by key, as intended. A file that is not valid YAML is left to jsonargparse's own message.

    Raises:
        ValueError: naming the file and the key (with both lines), or the config it names and the options to use.

    """
    for value in _config_values([str(a) for a in argv]):
        path = Path(value)
        if not path.is_file():
            continue  # a bundled name not resolved yet, or a missing file: reported by the parser
        try:
            content = yaml.load(path.read_text(encoding="utf-8"), Loader=_UniqueKeyLoader)  # noqa: S506 - safe
        except ValueError as err:
            raise ValueError(f"config {str(path)!r}: {err}; expected each key once.") from None
        except (yaml.YAMLError, UnicodeDecodeError, OSError):
            continue
        if not isinstance(content, dict):
            shown = "nothing (an empty file)" if content is None else f"a {type(content).__name__}"
            raise ValueError(
                f"config {str(path)!r} holds {shown}; expected a YAML mapping of options (seed_everything:, model:, "
                "data:, trainer:, ...)."
            )
        if "config" in content:
            raise ValueError(
                f"config {str(path)!r} names another config (config: {content['config']!r}), which a subcommand "
                "merges only in part (a section of this file replaces that config's whole section); give both "
                f"instead: --config {content['config']} --config {value}"
            )
