"""Callbacks of the training runs: a short progress bar, and the summary of the checkpoints a run saved."""

from __future__ import annotations

import os
from collections.abc import Sequence

from lightning.pytorch.callbacks import ModelCheckpoint, TQDMProgressBar

from lightning_app.checkpoint_io import read_checkpoint

__all__ = ["MetricsProgressBar", "checkpoint_summary"]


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


def _saved_best_score(callback: ModelCheckpoint) -> float | None:
    """The score of ``callback.best_model_path`` as its own file recorded it, or ``None`` if it cannot be read.

    A fit resumed in another folder (``--ckpt_path`` of an earlier run) reloads only the best checkpoint's path,
    not its score (Lightning's "The dirpath has changed" case): the checkpoint callback state saved in that file,
    when it was the best one, holds the score.
    """
    try:  # the reader of load_checkpoint and --ckpt_path: sizes first, weights only
        ckpt = read_checkpoint(callback.best_model_path)
    except (OSError, ValueError, RuntimeError):
        return None
    states = ckpt.get("callbacks", {}) if isinstance(ckpt, dict) else {}
    for state in states.values() if isinstance(states, dict) else ():
        if (
            isinstance(state, dict)
            and state.get("monitor") == callback.monitor
            and os.fspath(state.get("best_model_path", "")) == os.fspath(callback.best_model_path)
            and state.get("best_model_score") is not None
        ):
            return float(state["best_model_score"])
    return None


def checkpoint_summary(trainer) -> list[str]:
    """Two lines: the best checkpoint (with its monitored metric) and the last one, or ``none`` for either.

    "Best" is only said of a checkpoint chosen on a monitored metric: a ``ModelCheckpoint`` without ``monitor``
    (the 1-shot configs, which hold no frames out) keeps the latest steps, so such a run has no best checkpoint. The
    score of a best checkpoint that a resumed run inherited from its ``--ckpt_path`` (Lightning reloads its path
    only) is read from that checkpoint's file; where the file does not hold it, the line says so.
    """
    callbacks = [c for c in trainer.checkpoint_callbacks if isinstance(c, ModelCheckpoint)]
    best = next((c for c in callbacks if c.monitor and c.best_model_path), None)
    last = next((c.last_model_path for c in callbacks if c.last_model_path), None)
    if best is not None:
        value = best.best_model_score if best.best_model_score is not None else _saved_best_score(best)
        score = " = (not recorded in the checkpoint)" if value is None else f" = {float(value):.6g}"
        best_line = f"best checkpoint ({best.monitor}{score}): {best.best_model_path}"
    elif any(c.monitor for c in callbacks):
        best_line = "best checkpoint: none (no checkpoint was saved on the monitored metric)"
    else:
        best_line = "best checkpoint: none (no checkpoint monitors a metric)"
    return [best_line, f"last checkpoint: {last or 'none'}"]
