"""Lightning's harmless messages, silenced while a command of ``oasis-dc`` runs (and only then)."""

from __future__ import annotations

import contextlib
import logging
import warnings
from collections.abc import Iterator

__all__ = ["EVALUATION_COMMANDS", "RANK_ZERO_LOGGERS", "quiet_lightning"]

EVALUATION_COMMANDS = ("validate", "test", "predict")
"""The Lightning subcommands that score or predict (no checkpoint is saved, no logger unless asked for)."""


class _DropLitLoggerTip(logging.Filter):
    """Drop Lightning's advertisement for its cloud logger (a tip printed on every run, about a service)."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "try installing [litlogger]" not in record.getMessage()


RANK_ZERO_LOGGERS = ("lightning.pytorch.utilities.rank_zero", "lightning.fabric.utilities.rank_zero")


@contextlib.contextmanager
def quiet_lightning(subcommand: str | None) -> Iterator[None]:
    """Silence, while a command runs, the Lightning messages that are harmless for this command line.

    Each is matched by its message, only inside this context (the library and other programs see them all):

    * the "Tip: ... litlogger" line (an advertisement, printed whether or not a logger is declared);
    * the ``isinstance(treespec, LeafSpec)`` deprecation (Lightning's own use of a torch API: nothing a user of
      ``oasis-dc`` can change, and the call still works);
    * "Total length of ``list`` across ranks is zero": a 1-shot subset holds no frame out, so the DataModule's
      validation loader is ``[]`` on purpose (an empty ``DataLoader`` is a different message and still warns);
    * on ``validate``, ``test`` and ``predict`` only, "The dirpath has changed ...": those commands save no
      checkpoint, so the checkpoint callback's bookkeeping they do not reload is never used (on ``fit`` it is
      kept: a resumed run in another folder restarts its best-k bookkeeping, which a user should know);
    * "LightningCLI's args parameter is intended ...": we pass the parsed ``sys.argv`` on as ``args`` on purpose
      (after resolving bundled config names).

    Args:
        subcommand: ``"fit"``, ``"validate"``, ``"test"``, ``"predict"``, or ``None`` for a run built with
            ``run=False`` (``oasis-dc fewshot``, which fits and tests).

    """
    tip = _DropLitLoggerTip()
    loggers = [logging.getLogger(name) for name in RANK_ZERO_LOGGERS]
    for logger in loggers:
        logger.addFilter(tip)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=r"`isinstance\(treespec, LeafSpec\)` is deprecated")
            warnings.filterwarnings("ignore", message=r"Total length of `list` across ranks is zero\.")
            warnings.filterwarnings("ignore", message="LightningCLI's args parameter is intended")
            if subcommand in EVALUATION_COMMANDS:
                warnings.filterwarnings("ignore", message="The dirpath has changed from")
            yield
    finally:
        for logger in loggers:
            logger.removeFilter(tip)
