"""``oasis-dc fit | validate | test | predict``: the Lightning command line over the OASIS-DC module and data."""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from typing import Any

from lightning.pytorch.callbacks import BasePredictionWriter, ProgressBar
from lightning.pytorch.cli import LightningCLI

from lightning_app.callbacks import MetricsProgressBar, checkpoint_summary
from lightning_app.checkpoint_io import check_ckpt_path
from lightning_app.commands._parse_errors import check_sections
from lightning_app.commands._parser import LightningCommandParser, check_config_files, resolve_configs
from lightning_app.commands._quiet import EVALUATION_COMMANDS, quiet_lightning
from lightning_app.data_paths import check_data_paths, stages_read
from lightning_app.datamodule import DepthCompletionDataModule
from lightning_app.evaluation import metrics_table
from lightning_app.module import OASISLitModule
from lightning_app.writer import DepthPredictionWriter

__all__ = ["OASISCLI", "fit_options_error", "lightning_main", "untrained_warning"]

_DESCRIPTIONS = {
    "validate": "Score a model on the validation split. Its metrics are printed as a short table, rounded (mm to "
    "0.1, also in metres); --verbose=true prints Lightning's table at full precision instead.",
    "test": "Score a model on the test split. Its metrics are printed as a short table, rounded (mm to 0.1, also in "
    "metres); --verbose=true prints Lightning's table at full precision instead.",
    "predict": "Write the depth maps of the predict split (--writer.*). Without --ckpt_path, predict runs the "
    "untrained model (a randomly initialised refiner and head: a smoke test, not depth to use) and warns so in one "
    "line.",
}
"""The subcommands' help descriptions where oasis-dc's behaviour differs from Lightning's."""

_TRAINER_DEFAULTS = {"plugins": [{"class_path": "lightning_app.checkpoint_io.AtomicCheckpointIO"}]}
_CALLBACK_DEFAULTS = [
    {
        "class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
        "init_args": {"save_last": True, "filename": "{step}"},
    }
]


def untrained_warning(ckpt_path: Any) -> str | None:
    """The one-line warning of ``oasis-dc predict`` without ``--ckpt_path``, or ``None`` when one is given.

    Examples:
        >>> untrained_warning("run/last.ckpt") is None, untrained_warning(None).startswith("oasis-dc predict: warning:")
        (True, True)

    """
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


def _as_list(value: Any) -> list:
    return [] if value is None else list(value) if isinstance(value, list | tuple) else [value]


class OASISCLI(LightningCLI):
    """``LightningCLI`` with the OASIS-DC defaults: checkpoints, a logger for fit only, atomic saves, short outputs.

    * Callbacks: a checkpoint of the last step; the configs of regimes with held-out frames add a checkpoint on the
      validation RMSE (``val/rmse_mm``). The progress bar is :class:`~lightning_app.callbacks.MetricsProgressBar` (a
      few metrics, in metres) unless ``--trainer.callbacks`` holds a progress bar. ``predict`` writes the depth maps
      with a :class:`~lightning_app.writer.DepthPredictionWriter` (``--writer.output_dir``, default
      ``<trainer.default_root_dir>/predictions``; ``--writer.overwrite``, ``--writer.preview``, ``--writer.d_max``)
      unless ``--trainer.callbacks`` holds a prediction writer, and prints how many maps it wrote and where.
    * ``fit`` ends by printing the paths of the best and the last checkpoints
      (:func:`~lightning_app.callbacks.checkpoint_summary`).
    * Logging: the bundled configs declare a ``CSVLogger``; a logger's ``save_dir`` is linked to
      ``trainer.default_root_dir`` (logs and checkpoints land in ``<default_root_dir>/lightning_logs/version_N``).
      ``validate``, ``test`` and ``predict`` run without a logger (so without a new, nearly empty ``version_N``
      folder; their results are printed) unless ``--trainer.logger`` is on their command line.
    * Every checkpoint is saved through :class:`~lightning_app.checkpoint_io.AtomicCheckpointIO` (written beside its
      target, synced and renamed: a full disk leaves the previous checkpoint, never a truncated one);
      ``--trainer.plugins`` replaces that default, so a run that passes its own plugins should list it among them.
    * Checked when the options are parsed, before a Trainer or a run folder exists, each refused in one line that
      names the option: ``--ckpt_path`` (:func:`~lightning_app.checkpoint_io.check_ckpt_path`: a file that is no
      checkpoint of ``oasis-dc fit``), the dataset's paths (``--data.root``, ``--data.relative``, ...: a missing one,
      or a root without the sub-folders the command's stages read; :func:`~lightning_app.data_paths.check_data_paths`)
      and the typed options (``--data.shots`` a positive integer or null, ...).
    * ``predict`` without ``--ckpt_path`` runs the untrained model (useful as a smoke test); it warns in one line on
      stderr before anything is built (:func:`untrained_warning`).
    * ``validate`` and ``test`` print a short table of their metrics, rounded
      (:func:`~lightning_app.evaluation.metrics_table`), instead of Lightning's table at full precision;
      ``--verbose=true`` prints Lightning's table instead.
    * The parsers are :class:`~lightning_app.commands._parser.LightningCommandParser`: plain-text help, one-line
      parse errors.

    Args:
        model_class: the LightningModule (:class:`~lightning_app.module.OASISLitModule`).
        datamodule_class: the DataModule (:class:`~lightning_app.datamodule.DepthCompletionDataModule`).
        args: the options (``None``: ``sys.argv[1:]``; a dict or Namespace of options, as LightningCLI takes).
        check_paths: whether parsing checks the dataset's paths.
        parser_kwargs: more keyword arguments of the parsers, as LightningCLI takes them.
        **kwargs: LightningCLI's other arguments; ``parser_class``, ``seed_everything_default`` (0),
            ``save_config_kwargs`` (``overwrite``), ``trainer_defaults`` (the atomic checkpoints) and
            ``auto_configure_optimizers`` (``False``: the module configures its own) default to OASIS-DC's.

    """

    def __init__(
        self,
        model_class: Any = OASISLitModule,
        datamodule_class: Any = DepthCompletionDataModule,
        *,
        args: Any = None,
        check_paths: bool = True,
        parser_kwargs: dict[str, Any] | None = None,
        **kwargs: Any,
    ) -> None:
        given = sys.argv[1:] if args is None else args
        if isinstance(given, list | tuple):  # bundled names, and the bases the configs extend, as --config files
            args = given = resolve_configs([str(a) for a in given])
        self._argv = list(given) if isinstance(given, list) else []  # a dict of options: none
        check_config_files(self._argv)  # a key given twice: refused, not the last one taken
        self.check_paths = check_paths
        own: dict[str, Any] = {"prog": "oasis-dc", "argv": self._argv}
        for name in self.subcommands():
            own[name] = {"command": name, "argv": self._argv}
            own[name].update({"description": _DESCRIPTIONS[name]} if name in _DESCRIPTIONS else {})
        kwargs.setdefault("parser_class", LightningCommandParser)
        kwargs.setdefault("seed_everything_default", 0)
        kwargs.setdefault("save_config_kwargs", {"overwrite": True})
        kwargs.setdefault("trainer_defaults", _TRAINER_DEFAULTS)
        kwargs.setdefault("auto_configure_optimizers", False)
        super().__init__(
            model_class, datamodule_class, args=args, parser_kwargs={**own, **(parser_kwargs or {})}, **kwargs
        )

    def setup_parser(self, add_subcommands: bool, main_kwargs: dict, subparser_kwargs: dict) -> None:
        """LightningCLI's parsers; ``validate`` and ``test`` print the short table unless ``--verbose=true``."""
        super().setup_parser(add_subcommands, main_kwargs, subparser_kwargs)
        if add_subcommands:
            self.parser.set_defaults({"validate.verbose": False, "test.verbose": False})

    def add_arguments_to_parser(self, parser: LightningCommandParser) -> None:
        """The default checkpoint callback, the logger's folder, and ``predict``'s ``--writer.*`` options."""
        parser.set_defaults({"trainer.callbacks": _CALLBACK_DEFAULTS})
        parser.link_arguments("trainer.default_root_dir", "trainer.logger.init_args.save_dir", compute_fn=_run_folder)
        if getattr(parser, "command", None) == "predict":  # added to the callbacks in instantiate_trainer
            parser.add_class_arguments(DepthPredictionWriter, "writer", fail_untyped=False, sub_configs=True)

    def parse_arguments(self, parser: LightningCommandParser, args: Any) -> None:
        """Parse, then check the checkpoint and the dataset's paths before any Trainer makes ``version_N``."""
        super().parse_arguments(parser, args)
        subcommand = self.config.get("subcommand")
        section = self.config[subcommand] if subcommand else self.config  # run=False (fewshot): no subcommand
        if subcommand:  # before LightningCLI reads the file for its hyper-parameters
            check_ckpt_path(section.get("ckpt_path"))
        check_sections(section)
        data = section.get("data")
        if self.check_paths and data is not None:
            keys = ("dataset", "root", "relative", "dataset_args", "splits")
            stages = stages_read(subcommand, data.get("shots"), bool(data.get("one_sequence")))
            check_data_paths(*(data.get(key) for key in keys), stages=stages)
        if subcommand == "predict":
            warning = untrained_warning(section.get("ckpt_path"))
            if warning is not None:
                print(warning, file=sys.stderr, flush=True)

    def _logger_on_command_line(self) -> bool:
        return any(
            a == "--trainer.logger" or a.startswith(("--trainer.logger=", "--trainer.logger.")) for a in self._argv
        )

    def before_instantiate_classes(self) -> None:
        """``validate``, ``test`` and ``predict`` log nothing unless ``--trainer.logger`` is on their command line."""
        if self.subcommand in EVALUATION_COMMANDS and not self._logger_on_command_line():
            self.config[self.subcommand].trainer.logger = False

    def instantiate_trainer(self, **kwargs: Any):
        """The Trainer, with ``predict``'s writer and the progress bar unless the user's callbacks hold their own."""
        init = self.config_init.get(str(self.subcommand), self.config_init)
        trainer = {**init.get("trainer", {}), **kwargs}
        callbacks = _as_list(trainer.get("callbacks"))
        writer = init.get("writer")
        if writer is not None and not any(isinstance(c, BasePredictionWriter) for c in callbacks):
            callbacks.append(writer)
        if trainer.get("enable_progress_bar") is not False and not any(isinstance(c, ProgressBar) for c in callbacks):
            callbacks.append(MetricsProgressBar())
        return super().instantiate_trainer(**{**kwargs, "callbacks": callbacks})

    def after_fit(self) -> None:
        """Print the paths of the best and the last checkpoints."""
        if self.trainer.is_global_zero:
            print("\n".join(checkpoint_summary(self.trainer)), flush=True)

    def _print_metrics(self, stage: str) -> None:
        if self.trainer.is_global_zero and not self.config[self.subcommand].get("verbose"):
            print(metrics_table(dict(self.trainer.callback_metrics), stage), flush=True)

    def after_validate(self) -> None:
        """Print the validation metrics, rounded."""
        self._print_metrics("val")

    def after_test(self) -> None:
        """Print the test metrics, rounded."""
        self._print_metrics("test")

    def after_predict(self) -> None:
        """Say how many maps the writer wrote, and where."""
        if self.trainer.is_global_zero:
            for writer in self.trainer.callbacks:
                if isinstance(writer, DepthPredictionWriter):
                    print(writer.summary(), flush=True)


class _OptionsCheck(OASISCLI):
    """The options of one ``oasis-dc fewshot`` run, parsed as ``oasis-dc fit`` parses them; nothing is built."""

    def instantiate_classes(self) -> None:
        """Build nothing: parsing and its checks are all that is asked."""


def fit_options_error(args: Sequence[str], paths: bool = False) -> str | None:
    """``None`` if ``args`` parse as the options of one ``oasis-dc fewshot`` run, else what is wrong, in one line.

    The options are parsed as ``oasis-dc fit`` parses them (config files read, types and choices checked), nothing is
    instantiated, no seed is set and no Trainer is built.

    Args:
        args: ``--config FILE`` and ``--section.key=value`` options, as passed to :class:`OASISCLI` with ``run=False``.
        paths: also check the dataset's paths (:func:`~lightning_app.data_paths.check_data_paths`): a missing
            ``--data.root`` or ``--data.relative`` is then what is wrong.

    Returns:
        ``None``, or the one-line reason (the option named, what it expects and what was given).

    """
    import jsonargparse

    options = [*map(str, args), "--seed_everything=false"]  # a check seeds nothing: the run sets its own seed
    try:
        with quiet_lightning(None):
            _OptionsCheck(
                args=options,
                run=False,
                check_paths=paths,
                parser_kwargs={"exit_on_error": False},
                load_from_checkpoint_support=False,
            )
    except jsonargparse.ArgumentError as err:  # already one line (LightningCommandParser)
        return str(err)
    except (FileNotFoundError, ValueError) as err:  # check_data_paths, check_sections: one line naming the option
        return str(err)
    return None


def lightning_main(argv: list[str]) -> int:
    """Run ``LightningCLI`` on ``argv`` (a subcommand first: fit, validate, test or predict)."""
    subcommand = argv[0] if argv and argv[0] in OASISCLI.subcommands() else None
    with quiet_lightning(subcommand):
        OASISCLI(args=argv)
    return 0
