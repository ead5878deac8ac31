"""``oasis-dc fit | validate | test | predict``: the Lightning command line over the OASIS-DC module and data."""

from __future__ import annotations

import os
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

from lightning.pytorch.callbacks import BasePredictionWriter, ModelCheckpoint, ProgressBar, TQDMProgressBar
from lightning.pytorch.cli import LightningCLI

from lightning_app.datamodule import DepthCompletionDataModule
from lightning_app.module import OASISLitModule
from lightning_app.writer import DepthPredictionWriter

__all__ = ["CONFIG_DIR", "MetricsProgressBar", "OASISCLI", "checkpoint_summary", "lightning_main", "resolve_config"]

CONFIG_DIR = Path(__file__).resolve().parent / "configs"

_EVALUATION_COMMANDS = ("validate", "test", "predict")


class MetricsProgressBar(TQDMProgressBar):
    """Lightning's tqdm bar with a short postfix: a few metrics, lengths in metres.

    ``OASISLitModule`` logs seven values to the progress bar (the training loss and every validation metric, lengths
    in millimetres), which tqdm shows as ``val/rmse_mm=2.31e+3, ...``. This bar shows only ``metrics``, in that
    order, with a ``*_mm`` value converted to metres for display (``val_rmse=2.310 m``, 3 decimals: millimetres); the
    logged metrics (loggers, checkpoints, ``trainer.callback_metrics``) keep their names and units. A metric that is
    not logged yet (before the first validation) is left out. ``oasis-dc fit`` uses this bar unless
    ``--trainer.callbacks`` holds a progress bar or ``--trainer.enable_progress_bar=false``.

    Args:
        metrics: the logged names to show (``train/loss`` shows as ``loss``, ``val/rmse_mm`` as ``val_rmse``).
        refresh_rate: as :class:`~lightning.pytorch.callbacks.TQDMProgressBar`.
        process_position: as :class:`~lightning.pytorch.callbacks.TQDMProgressBar`.
        leave: as :class:`~lightning.pytorch.callbacks.TQDMProgressBar`.

    """

    def __init__(
        self,
        metrics: Sequence[str] = ("val/rmse_mm", "val/mae_mm", "train/loss"),
        refresh_rate: int = 1,
        process_position: int = 0,
        leave: bool = False,
    ) -> None:
        super().__init__(refresh_rate=refresh_rate, process_position=process_position, leave=leave)
        self.metrics = tuple(metrics)

    @staticmethod
    def label(name: str) -> str:
        """The postfix label of a logged name: ``train/loss`` -> ``loss``, ``val/rmse_mm`` -> ``val_rmse``."""
        name = name.removeprefix("train/").removesuffix("_mm")
        return name.replace("/", "_")

    @staticmethod
    def display(name: str, value: float) -> str:
        """A value as shown: ``*_mm`` in metres with 3 decimals (``2.310 m``), anything else to 3 significant digits."""
        value = float(value)
        return f"{value / 1000.0:.3f} m" if name.endswith("_mm") else f"{value:.3g}"

    def get_metrics(self, trainer, pl_module) -> dict[str, int | str | float | dict[str, float]]:
        items = super().get_metrics(trainer, pl_module)
        shown: dict[str, int | str | float | dict[str, float]] = {
            self.label(name): self.display(name, items[name]) for name in self.metrics if name in items
        }
        if "v_num" in items:  # the logger's version: the run's folder
            shown["v_num"] = items["v_num"]
        return shown


def checkpoint_summary(trainer) -> list[str]:
    """Two lines: the best checkpoint (with its monitored metric) and the last one, or ``none`` for either.

    "Best" is only said of a checkpoint chosen on a monitored metric: a ``ModelCheckpoint`` without ``monitor``
    (the 1-shot configs, which hold no frames out) keeps the latest steps, so such a run has no best checkpoint.
    """
    callbacks = [c for c in trainer.checkpoint_callbacks if isinstance(c, ModelCheckpoint)]
    best = next((c for c in callbacks if c.monitor and c.best_model_path), None)
    last = next((c.last_model_path for c in callbacks if c.last_model_path), None)
    if best is not None:
        score = "" if best.best_model_score is None else f" = {float(best.best_model_score):.6g}"
        best_line = f"best checkpoint ({best.monitor}{score}): {best.best_model_path}"
    elif any(c.monitor for c in callbacks):
        best_line = "best checkpoint: none (no checkpoint was saved on the monitored metric)"
    else:
        best_line = "best checkpoint: none (no checkpoint monitors a metric)"
    return [best_line, f"last checkpoint: {last or 'none'}"]


def _run_folder(default_root_dir: str | os.PathLike | None) -> str:
    """The logger's ``save_dir``: ``trainer.default_root_dir``, or (as the Trainer has it) the working directory."""
    return os.fspath(default_root_dir) if default_root_dir is not None else os.getcwd()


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
    """

    def __init__(self, *args, **kwargs) -> None:
        given = kwargs.get("args")
        if given is None:
            given = sys.argv[1:]
        self._argv = [str(a) for a in given] if isinstance(given, list | tuple) else []
        super().__init__(*args, **kwargs)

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
        return parser

    def _logger_on_command_line(self) -> bool:
        return any(
            a == "--trainer.logger" or a.startswith(("--trainer.logger=", "--trainer.logger.")) for a in self._argv
        )

    def before_instantiate_classes(self) -> None:
        if self.subcommand in _EVALUATION_COMMANDS and not self._logger_on_command_line():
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


def _one_line_parser_errors(command: str) -> None:
    """Make jsonargparse report a bad option in one line (not the usage block of every option) in this process."""
    import jsonargparse

    original = jsonargparse.ArgumentParser.error
    if getattr(original, "_oasis_one_line", False):
        return

    def error(self, message: str, ex: Exception | None = None):
        if not self.exit_on_error:  # a parser that raises (jsonargparse's own nested parsing): unchanged
            return original(self, message, ex)
        text = " ".join(str(message).split())
        sys.stderr.write(f"oasis-dc {command}: error: {text} (oasis-dc {command} --help lists the options)\n")
        self.exit(2)

    error._oasis_one_line = True  # type: ignore[attr-defined]
    jsonargparse.ArgumentParser.error = error  # type: ignore[method-assign]


def lightning_main(argv: list[str]) -> int:
    """Run ``LightningCLI`` on ``argv`` (a subcommand first: fit, validate, test or predict)."""
    if argv and argv[0] in ("fit", "validate", "test", "predict"):
        _one_line_parser_errors(argv[0])
    with warnings.catch_warnings():
        # we pass the parsed sys.argv on as ``args`` on purpose (after resolving bundled config names)
        warnings.filterwarnings("ignore", message="LightningCLI's args parameter is intended")
        OASISCLI(
            OASISLitModule,
            DepthCompletionDataModule,
            args=_with_resolved_configs(argv),
            seed_everything_default=0,
            save_config_kwargs={"overwrite": True},
            auto_configure_optimizers=False,
        )
    return 0
