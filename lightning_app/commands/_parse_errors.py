"""jsonargparse's parse errors of ``oasis-dc fit | validate | test | predict | fewshot``, as one short line each.

jsonargparse reports a value that fits none of a union's types by listing every type and every refusal over several
lines; ``data.dataset_args`` is a union of one typed dict per dataset, so a typo there lists four of them. The
parser of the commands (:class:`~lightning_app.commands._parser.LightningCommandParser`) shows each error through
:func:`one_line_parse_error` instead: the option, what it expects and what was given, on one line.
"""

from __future__ import annotations

import ast
import difflib
import re
import typing
from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["check_sections", "one_line_parse_error"]

_UNION = re.compile(
    r'Parser key "(?P<key>[\w.]+)": Does not validate against any of the Union subtypes Subtypes: \[(?P<types>.*?)\] '
    r"Errors: (?P<errors>.*?) Given value type: <class '\w+'> Given value: (?P<value>.*)$"
)
_KEY = re.compile(r'^Parser key "(?P<key>[\w.]+)": ')


def check_sections(section) -> None:
    """Refuse a ``model:``, ``data:`` or ``trainer:`` section that is not a mapping (``model: [1, 2]`` in a config).

    jsonargparse takes such a value and only the instantiation fails, with "functools.partial(...) argument after
    ** must be a mapping, not list".

    Args:
        section: the parsed options of one command (a ``jsonargparse.Namespace``).

    Raises:
        ValueError: naming the section, the expected mapping and the type and value given.

    """
    from jsonargparse import Namespace

    for key in ("model", "data", "trainer"):
        value = section.get(key)
        if value is not None and not isinstance(value, Namespace | dict):
            raise ValueError(
                f"`{key}:` (--{key}.*) must be a mapping of options (e.g. `{key}: {{...}}` in a config), got the "
                f"{type(value).__name__} {str(value)[:60]!r}."
            )


def _option_hint(parser, message: str) -> str:
    """`` (did you mean --trainer.max_steps?)`` for an unrecognised ``--trainer.max_stepz=2``, else ``""``."""
    match = re.match(r"unrecognized arguments: (\S+)", message, re.IGNORECASE)
    if match is None or "(did you mean " in message:  # an outer parser reports an inner one's error again
        return ""
    option = match[1].split("=", 1)[0]
    known = [o for o in getattr(parser, "_option_string_actions", {}) if o.startswith("--")]
    close = difflib.get_close_matches(option, known, n=1, cutoff=0.8)
    return f" (did you mean {close[0]}?)" if close else ""


def _chosen_dataset(argv: Sequence[str]) -> str:
    """The ``data.dataset`` that ``argv`` selects: its last ``--data.dataset`` or config file that sets it."""
    import inspect

    import yaml

    from lightning_app.datamodule import DepthCompletionDataModule

    name = inspect.signature(DepthCompletionDataModule.__init__).parameters["dataset"].default
    i = 0
    while i < len(argv):
        arg = argv[i]
        if arg in ("--config", "-c", "--data.dataset") and i + 1 < len(argv):
            key, value, i = arg, argv[i + 1], i + 2
        elif arg.startswith(("--config=", "--data.dataset=")):
            (key, value), i = arg.split("=", 1), i + 1
        else:
            i += 1
            continue
        if key == "--data.dataset":
            name = value
            continue
        try:
            data = (yaml.safe_load(Path(value).read_text()) or {}).get("data")
        except (OSError, yaml.YAMLError, AttributeError):
            continue
        if isinstance(data, dict) and isinstance(data.get("dataset"), str):
            name = data["dataset"]
    return name


def _given_dict(message: str) -> dict | None:
    """The dict in jsonargparse's ``Given value: {...}`` or ``Got value: {...}`` (the first that reads), or None."""
    for match in re.finditer(r"(?:Given|Got) value: \{", message):
        start, depth = match.end() - 1, 0
        for end in range(start, len(message)):
            depth += {"{": 1, "}": -1}.get(message[end], 0)
            if depth == 0:
                try:
                    value = ast.literal_eval(message[start : end + 1])
                except (ValueError, SyntaxError):
                    break
                if isinstance(value, dict):
                    return value
                break
    return None


def _not_a_mapping(message: str) -> str | None:
    """The line for a ``data.dataset_args`` that is no mapping (``--data.dataset_args=notamapping``), else None."""
    kind = re.search(r"Given value type: <class '(\w+)'>", message)
    value = re.search(r"Given value: (.*?)(?: \(oasis-dc |$)", message)
    if kind is None or kind.group(1) == "dict":
        return None
    shown = f" {value.group(1)[:60]!r}" if value else ""
    return (
        f"--data.dataset_args must be a mapping of the dataset's options (e.g. --data.dataset_args='{{height: 96}}'"
        f", or `dataset_args: {{height: 96}}` in a config), got the {kind.group(1)}{shown}"
    )


def _bad_value(typed_dict: type, given: dict[str, Any]) -> str | None:
    """``key=value is not a valid key (expected T).`` for the first value of ``given`` its typed dict refuses."""
    from jsonargparse import ArgumentParser

    hints = typing.get_type_hints(typed_dict)
    for key, value in given.items():
        parser = ArgumentParser(exit_on_error=False)
        parser.add_argument("--value", type=hints[key])
        try:
            parser.parse_object({"value": value})
        except Exception:  # noqa: BLE001 - any refusal of the value is the answer
            annotation = typed_dict.__annotations__[key]
            shown = getattr(annotation, "__forward_arg__", None) or getattr(annotation, "__name__", annotation)
            return f"{key}={value!r} is not a valid {key} (expected {shown})."
    return None


def _dataset_args_error(message: str, argv: Sequence[str]) -> str | None:
    """One short line for a ``data.dataset_args`` that fits no dataset (jsonargparse lists every union subtype).

    An unknown key is named with the closest one the chosen dataset takes (``hieght``: did you mean ``height``?); a
    known key with a value of the wrong type is named with its type. ``None`` when the message is of another kind.
    """
    if not message.startswith('Parser key "data.dataset_args"'):
        return None
    given = _given_dict(message)
    if given is None:
        return _not_a_mapping(message)
    from lightning_app.datamodule import DATASET_ARGS, DATASETS, check_dataset_args

    name = _chosen_dataset(argv)
    if name not in DATASETS:  # a bad --data.dataset is reported on its own
        return None
    head = f"--data.dataset_args of dataset {name!r}"
    try:
        check_dataset_args(DATASETS[name], given)  # the DataModule's check: the unknown key, with the closest one
    except ValueError as err:
        text = str(err)
        if text.startswith("dataset_args has "):  # "dataset_args has 'hieght', which ... (did you mean 'height'?)"
            return f"{head} has {text.removeprefix('dataset_args has ')}"
        return f"{head}: {text}"
    typed_dict = DATASET_ARGS[name]
    bad = _bad_value(typed_dict, given) if set(given) <= set(typed_dict.__annotations__) else None
    if bad is not None:
        return f"{head}: {bad}"
    return f"{head}: {given!r} fits no dataset's arguments ({DATASETS[name].__name__} takes them)."


def _union_error(message: str) -> str | None:
    """``--data.shots: expected PositiveInt or null, got 0 (...)`` for a value that fits none of a union's types."""
    match = _UNION.match(message)
    if match is None:
        return None
    types = [t.rsplit(".", 1)[-1] for t in re.findall(r"<class '([\w.]+)'>", match["types"])]
    shown = " or ".join("null" if t == "NoneType" else t for t in types) or match["types"]
    errors = [e.strip() for e in re.split(r"(?:^| )- ", match["errors"]) if e.strip()]
    reasons = [e for e in errors if e != "Expected a <class 'NoneType'>"]
    why = f" ({'; '.join(reasons)[:200]})" if reasons else ""
    return f"--{match['key']}: expected {shown}, got {match['value'][:60]}{why}"


def one_line_parse_error(message: str, argv: Sequence[str], parser=None) -> str:
    """The error ``message`` of jsonargparse for the options ``argv``, as one short line.

    Args:
        message: what jsonargparse says (several lines, or the union subtypes of a typed dict).
        argv: the options that were parsed (a config file among them is read for the chosen dataset).
        parser: the parser that refused them, to suggest the closest option to an unrecognised one.

    Returns:
        The line: ``Parser key "data.shots": ...`` is written as ``--data.shots: ...``, a union's refusals as what
        it expects, and an unrecognised option with the closest known one.

    Examples:
        >>> one_line_parse_error('Parser key "data.batch_size": Not of type PositiveInt: 0 does not conform', [])
        '--data.batch_size: Not of type PositiveInt: 0 does not conform'

    """
    text = " ".join(str(message).split())
    try:
        shaped = _dataset_args_error(text, argv) or _union_error(text)
    except Exception:  # noqa: BLE001 - shaping a message must never hide it: jsonargparse's own is shown instead
        shaped = None
    if shaped is not None:
        return shaped
    text = _KEY.sub(lambda m: f"--{m['key']}: ", text)
    return text + (_option_hint(parser, text) if parser is not None else "")
