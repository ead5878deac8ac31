"""``oasis-dc fit | validate | test | predict``: the Lightning command line over the OASIS-DC module and data."""

from __future__ import annotations

import os
import re
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from jsonargparse import DefaultHelpFormatter
from lightning.pytorch.callbacks import BasePredictionWriter, ProgressBar
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI

from lightning_app.callbacks import MetricsProgressBar, checkpoint_summary
from lightning_app.checkpoint_io import check_ckpt_path
from lightning_app.commands._args import CONFIG_DIR
from lightning_app.commands._quiet import EVALUATION_COMMANDS, quiet_lightning
from lightning_app.data_paths import check_data_paths, stages_read
from lightning_app.datamodule import DepthCompletionDataModule
from lightning_app.evaluation import metrics_table
from lightning_app.module import OASISLitModule
from lightning_app.writer import DepthPredictionWriter

__all__ = [
    "CONFIG_DIR",
    "MetricsProgressBar",
    "OASISCLI",
    "PlainArgumentParser",
    "PlainHelpFormatter",
    "check_ckpt_path",
    "checkpoint_summary",
    "fit_options_error",
    "lightning_main",
    "metrics_table",
    "plain_text",
    "quiet_lightning",
    "resolve_config",
    "untrained_warning",
]


# ------------------------------------------------------------------------------------------------ readable help
_ROLE = re.compile(r":(?:[a-z]+:)?[a-z]+:`(?P<tilde>~?)(?P<body>[^`]*)`")  # :class:`~a.b.C`, :py:func:`f`
_LINK = re.compile(r"`(?P<text>[^`<]+?)\s*<(?P<target>[^>`]+)>`__?")  # `text <https://...>`_
_REFERENCE = re.compile(r"`(?P<text>[^`]+)`__?")  # `text`_
_LITERAL = re.compile(r"``(?P<body>.+?)``", re.DOTALL)  # ``None``


def _role_text(match: re.Match) -> str:
    body = match["body"]
    titled = re.fullmatch(r"(?s)(.+?)\s*<[^>]*>", body)  # :ref:`the CLI docs <lightning-cli>` -> the CLI docs
    if titled:
        return titled[1]
    return body.rsplit(".", 1)[-1] if match["tilde"] else body


def plain_text(text: str) -> str:
    """``text`` without reST markup, as the help of the commands shows docstrings.

    A role keeps its text (the last name of a ``~``-path, the title of a titled reference), a literal loses its double
    backquotes, and a link keeps its text and its address.

    Examples:
        >>> plain_text(":class:`~oasis_modules.TrustedAnchors` and ``None``; see :data:`MAX_SKIPPED_IN_A_ROW`")
        'TrustedAnchors and None; see MAX_SKIPPED_IN_A_ROW'
        >>> plain_text("`Semantics <https://docs.pytorch.org/x.html>`_")
        'Semantics (https://docs.pytorch.org/x.html)'

    """
    text = _ROLE.sub(_role_text, text)
    text = _LINK.sub(lambda m: f"{m['text']} ({m['target']})", text)
    text = _REFERENCE.sub(lambda m: m["text"], text)
    return _LITERAL.sub(lambda m: m["body"], text)


class PlainHelpFormatter(DefaultHelpFormatter):
    """jsonargparse's help formatter, with the reST markup of docstrings (the project's and Lightning's) removed.

    The help of ``fit``, ``validate``, ``test`` and ``predict`` is built from docstrings; this shows them as text
    (:func:`plain_text`), before they are wrapped.
    """

    def _get_help_string(self, action) -> str:
        return plain_text(super()._get_help_string(action))

    def _format_text(self, text: str) -> str:
        return super()._format_text(plain_text(text))

    def start_section(self, heading: str | None) -> None:
        super().start_section(plain_text(heading) if heading else heading)


class PlainArgumentParser(LightningArgumentParser):
    """Lightning's argument parser, with :class:`PlainHelpFormatter` unless another ``formatter_class`` is given.

    The ``--*.help CLASS`` screens (``--data.dataset_args.help SyntheticArgs``, ``--model.model.help OASISDC``,
    ``--trainer.callbacks.help MetricsProgressBar``) are printed by a new parser that jsonargparse builds as
    ``type(parser)(description=...)``, without the formatter of the command's parser: being that type, they show
    their docstrings as plain text too.
    """

    def __init__(self, *args: Any, formatter_class: type = PlainHelpFormatter, **kwargs: Any) -> None:
        super().__init__(*args, formatter_class=formatter_class, **kwargs)


def check_shots(value: Any) -> None:
    """Refuse a ``--data.shots`` under 1 when the options are parsed, before a Trainer makes ``version_N``.

    The subset itself (:func:`~oasis_modules.data.fewshot_subset`) refuses it too, but only once the Trainer runs,
    after the run folder exists; whether ``shots`` exceeds the training split needs the data, so that stays there.

    Args:
        value: the parsed ``--data.shots`` (``None``: the whole training split).

    Raises:
        ValueError: if ``value`` is not ``None`` and not a positive integer; the message names ``--data.shots``.

    """
    if value is None:
        return
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(
            f"--data.shots must be a positive number of labelled frames (1, 10, 100, ...) or null for the whole "
            f"training split, got {value!r}."
        )


def untrained_warning(ckpt_path: Any) -> str | None:
    """The one-line warning of ``oasis-dc predict`` without ``--ckpt_path``, or ``None`` when one is given."""
    if ckpt_path is not None and os.fspath(ckpt_path) != "":
        return None
    return (
        "oasis-dc predict: warning: no --ckpt_path: the maps come from an untrained model (a randomly initialised "
        "refiner and head over the prior); pass --ckpt_path <run>/lightning_logs/version_N/checkpoints/last.ckpt "
        "(or best-*.ckpt) of `oasis-dc fit` for trained ones"
    )


def _run_folder(default_root_dir: str | os.PathLike | None) -> str:
    """The logger's ``save_dir``: ``trainer.default_root_dir``, or (as the Trainer has it) the working directory."""
    return os.fspath(default_root_dir) if default_root_dir is not None else os.getcwd()


_UNTRAINED_HELP = (
    "Without it, predict runs the untrained model (a randomly initialised refiner and head: a smoke test, not "
    "depth to use) and warns so in one line."
)
_VERBOSE_HELP = (
    "oasis-dc's default is false: a short table of the metrics, rounded (mm to 0.1, also in metres), is printed "
    "after the run; true prints Lightning's table at full precision instead."
)


def _amend_help(parser, dest: str, text: str) -> None:
    """Append ``text`` to the help of the option ``dest`` of ``parser`` (a method argument Lightning documents)."""
    for action in parser._actions:
        if action.dest == dest:
            action.help = f"{action.help.rstrip()} {text}" if action.help else text


class OASISCLI(LightningCLI):
    """``LightningCLI`` with the OASIS-DC defaults: checkpoints, a logger for fit only, atomic saves, short outputs.

    * Callbacks: a checkpoint of the last step; the configs of regimes with held-out frames add a checkpoint on the
      validation RMSE (``val/rmse_mm``). The progress bar is :class:`MetricsProgressBar` (a few metrics, in metres)
      unless ``--trainer.callbacks`` holds a progress bar. ``predict`` writes the depth maps with a
      :class:`~lightning_app.writer.DepthPredictionWriter` (``--writer.output_dir``, default
      ``<trainer.default_root_dir>/predictions``; ``--writer.overwrite``, ``--writer.preview``, ``--writer.d_max``)
      unless ``--trainer.callbacks`` holds a prediction writer, and prints how many maps it wrote and where.
    * ``fit`` ends by printing the paths of the best and the last checkpoints (:func:`checkpoint_summary`).
    * Logging: the bundled configs declare a ``CSVLogger``; a logger's ``save_dir`` is linked to
      ``trainer.default_root_dir`` (logs and checkpoints land in ``<default_root_dir>/lightning_logs/version_N``).
      ``validate``, ``test`` and ``predict`` run without a logger (so without a new, nearly empty ``version_N``
      folder; their results are printed) unless ``--trainer.logger`` is on their command line.
    * Every checkpoint is saved through :class:`~lightning_app.checkpoint_io.AtomicCheckpointIO` (written beside its
      target, synced and renamed: a full disk leaves the previous checkpoint, never a truncated one);
      ``--trainer.plugins`` replaces that default, so a run that passes its own plugins should list it among them.
    * ``--ckpt_path`` is checked when the options are parsed (:func:`check_ckpt_path`): a file that is no checkpoint
      of ``oasis-dc fit`` is refused in one line, before a Trainer or a run folder exists.
    * The dataset's paths (``--data.root``, ``--data.relative``, ...) are checked when the options are parsed
      (:func:`~lightning_app.data_paths.check_data_paths`): a missing one, or a root without the sub-folders the
      command's stages read (``rgb/``, ``data_depth_velodyne/train``, ...), is refused in one line that names the
      option, before a Trainer or a run folder exists.
    * ``predict`` without ``--ckpt_path`` runs the untrained model (useful as a smoke test); it warns in one line on
      stderr before anything is built (:func:`untrained_warning`).
    * ``validate`` and ``test`` print a short table of their metrics, rounded (:func:`metrics_table`), instead of
      Lightning's table at full precision; ``--verbose=true`` prints Lightning's table instead.
    * The help, and the ``--*.help CLASS`` screens, show the docstrings they are built from as plain text
      (:class:`PlainHelpFormatter`, :class:`PlainArgumentParser`).
    """

    check_paths = True
    """Whether parsing checks the dataset's paths (:func:`fit_options_error` parses without, unless asked)."""

    def __init__(self, *args, **kwargs) -> None:
        given = kwargs.get("args")
        if given is None:
            given = sys.argv[1:]
        self._argv = [str(a) for a in given] if isinstance(given, list | tuple) else []
        kwargs.setdefault("parser_class", PlainArgumentParser)  # the `--*.help CLASS` screens are of its type
        super().__init__(*args, **kwargs)

    def init_parser(self, **kwargs):
        kwargs.setdefault("formatter_class", PlainHelpFormatter)
        return super().init_parser(**kwargs)

    def parse_arguments(self, parser, args) -> None:
        super().parse_arguments(parser, args)
        subcommand = self.config.get("subcommand")
        section = self.config[subcommand] if subcommand else self.config  # run=False (fewshot): no subcommand
        if subcommand:  # before LightningCLI reads the file for its hyper-parameters, and before any Trainer
            check_ckpt_path(section.get("ckpt_path"))
        _check_sections(section)
        data = section.get("data")
        if data is not None:
            check_shots(data.get("shots"))
        if self.check_paths and data is not None:  # before the Trainer makes lightning_logs/version_N
            keys = ("dataset", "root", "relative", "dataset_args", "splits")
            stages = stages_read(subcommand, data.get("shots"), bool(data.get("one_sequence")))
            check_data_paths(*(data.get(key) for key in keys), stages=stages)
        if subcommand == "predict":
            warning = untrained_warning(section.get("ckpt_path"))
            if warning is not None:
                print(warning, file=sys.stderr, flush=True)

    def add_arguments_to_parser(self, parser) -> None:
        parser.set_defaults(
            {
                "trainer.callbacks": [
                    {
                        "class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                        "init_args": {"save_last": True, "filename": "{step}"},
                    }
                ],
                "trainer.plugins": [{"class_path": "lightning_app.checkpoint_io.AtomicCheckpointIO"}],
            }
        )
        parser.link_arguments("trainer.default_root_dir", "trainer.logger.init_args.save_dir", compute_fn=_run_folder)

    # _prepare_subcommand_parser, _get, _parser and _instantiate_trainer are LightningCLI internals (the same in
    # lightning 2.4 to 2.6): LightningCLI has no public hook for a callback of one subcommand, or one that depends on
    # the parsed trainer options (a progress bar with enable_progress_bar=false is an error).
    def _prepare_subcommand_parser(self, klass: type, subcommand: str, **kwargs):
        parser = super()._prepare_subcommand_parser(klass, subcommand, **kwargs)
        if subcommand == "predict":  # a forced callback of predict only: --writer.output_dir, --writer.overwrite, ...
            parser.add_lightning_class_args(DepthPredictionWriter, "writer")
            _amend_help(parser, "ckpt_path", _UNTRAINED_HELP)
        if subcommand in ("validate", "test"):  # our rounded table instead of Lightning's full-precision one
            parser.set_defaults(verbose=False)
            _amend_help(parser, "verbose", _VERBOSE_HELP)
        return parser

    def _logger_on_command_line(self) -> bool:
        return any(
            a == "--trainer.logger" or a.startswith(("--trainer.logger=", "--trainer.logger.")) for a in self._argv
        )

    def before_instantiate_classes(self) -> None:
        if self.subcommand in EVALUATION_COMMANDS and not self._logger_on_command_line():
            self.config[self.subcommand].trainer.logger = False

    def instantiate_trainer(self, **kwargs):
        config = {**self._get(self.config_init, "trainer", default={}), **kwargs}
        own = config.get("callbacks")
        own = [] if own is None else list(own) if isinstance(own, list | tuple) else [own]
        extra = [self._get(self.config_init, key) for key in self._parser(self.subcommand).callback_keys]
        if any(isinstance(c, BasePredictionWriter) for c in own):  # the user's writer replaces the default one
            extra = [c for c in extra if not isinstance(c, DepthPredictionWriter)]
        if config.get("enable_progress_bar") is not False and not any(isinstance(c, ProgressBar) for c in own + extra):
            extra.append(MetricsProgressBar())
        config["callbacks"] = own
        return self._instantiate_trainer(config, extra)

    def after_fit(self) -> None:
        if self.trainer.is_global_zero:
            print("\n".join(checkpoint_summary(self.trainer)), flush=True)

    def _print_metrics(self, stage: str) -> None:
        if self.trainer.is_global_zero and not self.config[self.subcommand].get("verbose"):
            print(metrics_table(dict(self.trainer.callback_metrics), stage), flush=True)

    def after_validate(self) -> None:
        self._print_metrics("val")

    def after_test(self) -> None:
        self._print_metrics("test")

    def after_predict(self) -> None:
        if self.trainer.is_global_zero:
            for writer in self.trainer.callbacks:
                if isinstance(writer, DepthPredictionWriter):
                    print(writer.summary(), flush=True)


def resolve_config(value: str) -> str:
    """A config path as given, or the name of a bundled config (``kitti_1shot`` -> ``configs/kitti_1shot.yaml``)."""
    path = Path(value)
    if path.exists():
        return str(path)
    bundled = CONFIG_DIR / (value if value.endswith((".yaml", ".yml")) else f"{value}.yaml")
    if bundled.exists():
        return str(bundled)
    names = sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))
    raise FileNotFoundError(f"config {value!r} is neither a file nor a bundled config; bundled: {', '.join(names)}.")


def _with_resolved_configs(argv: list[str]) -> list[str]:
    out, i = [], 0
    while i < len(argv):
        arg = argv[i]
        if arg in ("--config", "-c") and i + 1 < len(argv):
            out += [arg, resolve_config(argv[i + 1])]
            i += 2
            continue
        if arg.startswith("--config="):
            out.append("--config=" + resolve_config(arg.split("=", 1)[1]))
        else:
            out.append(arg)
        i += 1
    return out


_ERROR_CONTEXT: dict[str, Any] = {"command": "fit", "argv": []}
"""The command and the options whose parse errors :func:`_one_line_parser_errors` reports (the last run's)."""


def _option_hint(parser, message: str) -> str:
    """`` (did you mean --trainer.max_steps?)`` for an unrecognised ``--trainer.max_stepz=2``, else ``""``."""
    import difflib

    match = re.match(r"unrecognized arguments: (\S+)", message, re.IGNORECASE)
    if match is None:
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
    import ast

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


def _check_sections(section) -> None:
    """Refuse a ``model:``, ``data:`` or ``trainer:`` section that is not a mapping (``model: [1, 2]`` in a config).

    jsonargparse takes such a value and only the instantiation fails, with "functools.partial(...) argument after
    ** must be a mapping, not list".

    Raises:
        ValueError: naming the section, the expected mapping and the type and value given.

    """
    from jsonargparse import Namespace

    for key in ("model", "data", "trainer"):
        value = section.get(key)
        if value is not None and not isinstance(value, (Namespace, dict)):
            raise ValueError(
                f"`{key}:` (--{key}.*) must be a mapping of options (e.g. `{key}: {{...}}` in a config), got the "
                f"{type(value).__name__} {str(value)[:60]!r}."
            )


def _dataset_args_error(message: str, argv: Sequence[str]) -> str | None:
    """One short line for a ``data.dataset_args`` that fits no dataset (jsonargparse lists every union subtype).

    An unknown key is named with the closest one the chosen dataset takes (``hieght``: did you mean ``height``?); a
    known key with a value of the wrong type is named with its type. ``None`` when the message is of another kind.
    """
    if not message.startswith('Parser key "data.dataset_args"'):
        return None
    given = _given_dict(message)
    if given is None:
        kind = re.search(r"Given value type: <class '(\w+)'>", message)
        value = re.search(r"Given value: (.*?)(?: \(oasis-dc |$)", message)
        if kind is None or kind.group(1) == "dict":
            return None
        shown = f" {value.group(1)[:60]!r}" if value else ""
        return (
            f"--data.dataset_args must be a mapping of the dataset's options (e.g. --data.dataset_args='{{height: 96}}'"
            f", or `dataset_args: {{height: 96}}` in a config), got the {kind.group(1)}{shown}"
        )
    import typing

    from jsonargparse import ArgumentParser

    from lightning_app.datamodule import DATASETS, DepthCompletionDataModule, _check_dataset_args

    name = _chosen_dataset(argv)
    cls = DATASETS.get(name)
    if cls is None:  # a bad --data.dataset is reported on its own
        return None
    head = f"--data.dataset_args of dataset {name!r}"
    try:
        _check_dataset_args(cls, given)  # the DataModule's check: the unknown key, with the closest known one
    except ValueError as err:
        text = str(err)
        if text.startswith("dataset_args has "):  # "dataset_args has 'hieght', which ... (did you mean 'height'?)"
            return f"{head} has {text.removeprefix('dataset_args has ')}"
        return f"{head}: {text}"
    hint = typing.get_type_hints(DepthCompletionDataModule.__init__).get("dataset_args")
    for option in typing.get_args(hint):  # the typed dicts of the datasets: the one of this dataset types the keys
        if not typing.is_typeddict(option) or not all(key in option.__annotations__ for key in given):
            continue
        for key, value in given.items():
            annotation = option.__annotations__[key]
            parser = ArgumentParser(exit_on_error=False)
            parser.add_argument("--value", type=typing.get_type_hints(option)[key])
            try:
                parser.parse_object({"value": value})
            except Exception:  # noqa: BLE001 - any refusal of the value is the answer
                shown = getattr(annotation, "__forward_arg__", None) or getattr(annotation, "__name__", annotation)
                return f"{head}: {key}={value!r} is not a valid {key} (expected {shown})."
    return f"{head}: {given!r} fits no dataset's arguments ({cls.__name__} takes them)."


def one_line_parse_error(message: str, argv: Sequence[str], parser=None) -> str:
    """The error ``message`` of jsonargparse for the options ``argv``, as one short line.

    Args:
        message: what jsonargparse says (several lines, or the union subtypes of a typed dict).
        argv: the options that were parsed (a config file among them is read for the chosen dataset).
        parser: the parser that refused them, to suggest the closest option to an unrecognised one.

    """
    text = " ".join(str(message).split())
    try:
        shaped = _dataset_args_error(text, argv)
    except Exception:  # noqa: BLE001 - shaping a message must never hide it: jsonargparse's own is shown instead
        shaped = None
    if shaped is not None:
        return shaped
    return text + (_option_hint(parser, text) if parser is not None else "")


def _one_line_parser_errors(command: str, argv: Sequence[str]) -> None:
    """Make jsonargparse report a bad option in one line (not the usage block of every option) in this process."""
    import jsonargparse

    _ERROR_CONTEXT.update(command=command, argv=list(argv))
    original = jsonargparse.ArgumentParser.error
    if getattr(original, "_oasis_one_line", False):
        return

    def error(self, message: str, ex: Exception | None = None):
        if not self.exit_on_error:  # a parser that raises (jsonargparse's own nested parsing): unchanged
            return original(self, message, ex)
        name = _ERROR_CONTEXT["command"]
        text = one_line_parse_error(message, _ERROR_CONTEXT["argv"], self)
        sys.stderr.write(f"oasis-dc {name}: error: {text} (oasis-dc {name} --help lists the options)\n")
        self.exit(2)

    error._oasis_one_line = True  # type: ignore[attr-defined]
    jsonargparse.ArgumentParser.error = error  # type: ignore[method-assign]


class _ParseOnlyCLI(OASISCLI):
    """The parser of one ``oasis-dc fewshot`` run (``run=False``), raising on a bad option; it builds nothing."""

    check_paths = False

    def _set_seed(self) -> None:  # a LightningCLI internal (2.x): seeding is the run's business, not the check's
        pass

    def _add_instantiators(self) -> None:  # a LightningCLI internal (2.x): nothing is instantiated here (and
        pass  # jsonargparse >= 4.49 warns that add_instantiator is deprecated, a warning no user can act on)

    def before_instantiate_classes(self) -> None:
        pass

    def instantiate_classes(self) -> None:
        pass


def fit_options_error(args: Sequence[str], paths: bool = False) -> str | None:
    """``None`` if ``args`` parse as the options of one ``oasis-dc fewshot`` run, else what is wrong, in one line.

    The options are parsed as ``oasis-dc fit`` parses them (config files read, types and choices checked), nothing is
    instantiated and no Trainer is built.

    Args:
        args: ``--config FILE`` and ``--section.key=value`` options, as passed to :class:`OASISCLI` with ``run=False``.
        paths: also check the dataset's paths (:func:`~lightning_app.data_paths.check_data_paths`): a missing
            ``--data.root`` or ``--data.relative`` is then what is wrong.

    """
    import jsonargparse

    args = [str(a) for a in args]
    cli = _ParseOnlyCLI.__new__(_ParseOnlyCLI)  # kept when __init__ raises: its parser suggests the closest option
    cli.check_paths = paths
    try:
        with quiet_lightning(None):
            cli.__init__(
                OASISLitModule,
                DepthCompletionDataModule,
                args=args,
                run=False,
                parser_kwargs={"exit_on_error": False},
                auto_configure_optimizers=False,
            )
    except jsonargparse.ArgumentError as err:
        return one_line_parse_error(str(err), args, getattr(cli, "parser", None))
    except (FileNotFoundError, ValueError) as err:  # check_data_paths, check_shots: one line naming the option
        return str(err)
    return None


def lightning_main(argv: list[str]) -> int:
    """Run ``LightningCLI`` on ``argv`` (a subcommand first: fit, validate, test or predict)."""
    args = _with_resolved_configs(argv)
    subcommand = argv[0] if argv and argv[0] in ("fit", "validate", "test", "predict") else None
    if subcommand is not None:
        _one_line_parser_errors(subcommand, args[1:])
    with quiet_lightning(subcommand):
        OASISCLI(
            OASISLitModule,
            DepthCompletionDataModule,
            args=args,
            seed_everything_default=0,
            save_config_kwargs={"overwrite": True},
            auto_configure_optimizers=False,
        )
    return 0
