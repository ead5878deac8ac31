"""Atomic checkpoint saves: a checkpoint is written beside its target, synced, and renamed into place.

Lightning's :class:`~lightning.pytorch.plugins.io.TorchCheckpointIO` writes through an ``fsspec`` transaction whose
temporary file lies in the system's temporary folder, then moves it; across filesystems that move is a copy, and a
full disk leaves a truncated ``last.ckpt`` or ``step=N.ckpt`` under a valid name, in place of the good one.
:class:`AtomicCheckpointIO` writes a temporary file in the checkpoint's own folder instead, flushes and fsyncs it,
and ``os.replace``-s it onto the name: a reader sees the old file or the new one, never part of one. A save also
removes the temporary files a killed run (``kill -9``) left in that folder, as the map writers do
(:mod:`oasis_modules.mde.maps_io`: only ``.<name>.<8 characters>.tmp`` regular files older than an hour). The
OASIS-DC command line (:mod:`lightning_app.commands.train`) and the fine-tuning recipe (:mod:`lightning_app.recipe`) use
it for every run.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path
from typing import Any

import torch
from lightning.fabric.utilities.cloud_io import _is_local_file_protocol
from lightning.fabric.utilities.types import _PATH
from lightning.pytorch.plugins.io import TorchCheckpointIO

from oasis_modules.mde.maps_io import _remove_stale_temporaries

__all__ = ["AtomicCheckpointIO"]

_TMP_SUFFIX = ".tmp"  # the temporary file of ``last.ckpt`` is ``.last.ckpt.<random>.tmp``, in the same folder


def _sweep_stale(folder: Path, swept: set[Path]) -> None:
    """Remove our stale temporaries in ``folder`` and, once per run root, in its sibling runs' checkpoint folders.

    Lightning saves a new run into a new ``<root>/lightning_logs/version_N/checkpoints``; a save killed in an
    earlier run left its temporary in ``version_M/checkpoints``, which no later save would visit. So the first save
    into a ``checkpoints`` folder two levels under a root also sweeps ``<root>/*/checkpoints``. Only our own
    temporaries older than the age limit go (:func:`~oasis_modules.mde.maps_io._remove_stale_temporaries`).
    """
    _remove_stale_temporaries(folder)  # left by a run killed during a save; never raises
    if folder.name != "checkpoints":
        return
    root = folder.parent.parent
    if root in swept:
        return
    swept.add(root)
    for sibling in root.glob("*/checkpoints"):
        if sibling != folder and sibling.is_dir():
            _remove_stale_temporaries(sibling)


def _create_beside(dest: Path) -> tuple[int, Path]:
    """Create a new hidden temporary file beside ``dest``, with the permissions ``open`` would give (umask)."""
    while True:
        tmp = dest.with_name(f".{dest.name}.{secrets.token_hex(4)}{_TMP_SUFFIX}")
        try:
            return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666), tmp
        except FileExistsError:
            continue


def _fsync_folder(folder: Path) -> None:
    """Make a rename in ``folder`` durable; a no-op where folders cannot be opened (Windows)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _os_error_in(err: BaseException) -> OSError | None:
    """``err`` itself if it is an ``OSError``, else the first one in its chain of causes and contexts."""
    seen: set[int] = set()
    while err is not None and id(err) not in seen:
        if isinstance(err, OSError):
            return err
        seen.add(id(err))
        err = err.__cause__ or err.__context__
    return None


class AtomicCheckpointIO(TorchCheckpointIO):
    """:class:`~lightning.pytorch.plugins.io.TorchCheckpointIO` that saves local checkpoints atomically.

    The checkpoint is written by ``torch.save`` to a hidden temporary file beside the target (``.<name>.<random>.tmp``,
    so in the same filesystem), flushed, fsynced and renamed onto the target with ``os.replace``; the folder is
    fsynced after. If anything fails (a full disk, an interrupt) the temporary file is removed and the file already
    under the name, the previous good checkpoint, is left as it was. Before it writes, a save removes the stale
    temporary files of a killed run in the folder (ours only: ``.<name>.<8 characters>.tmp``, older than an hour).
    Remote paths (``s3://...``) are saved by Lightning's own plugin. Loading and removing are Lightning's.

    Examples:
        >>> import tempfile, pathlib
        >>> folder = pathlib.Path(tempfile.mkdtemp())
        >>> AtomicCheckpointIO().save_checkpoint({"global_step": 3}, folder / "last.ckpt")
        >>> torch.load(folder / "last.ckpt", weights_only=True), [p.name for p in folder.iterdir()]
        ({'global_step': 3}, ['last.ckpt'])

    """

    def __init__(self) -> None:
        super().__init__()
        self._swept: set[Path] = set()  # run roots whose sibling checkpoint folders were swept of stale temporaries

    def save_checkpoint(self, checkpoint: dict[str, Any], path: _PATH, storage_options: Any | None = None) -> None:
        """Save ``checkpoint`` to ``path`` atomically.

        Args:
            checkpoint: the state Lightning dumps (model, optimizers, loops, callbacks).
            path: the target file; its folder is made if missing.
            storage_options: not supported (as in ``TorchCheckpointIO``).

        Raises:
            TypeError: if ``storage_options`` is given.
            OSError: if the checkpoint cannot be written (its ``errno`` kept, e.g. ``ENOSPC``); the message names the
                file, and the file under that name is unchanged.

        """
        if storage_options is not None:
            raise TypeError(
                f"storage_options is not supported by {type(self).__name__}.save_checkpoint, got {storage_options!r}."
            )
        if not _is_local_file_protocol(path):
            super().save_checkpoint(checkpoint, path)
            return
        dest = Path(os.fspath(path).removeprefix("file://"))
        dest.parent.mkdir(parents=True, exist_ok=True)
        _sweep_stale(dest.parent, self._swept)
        fd, tmp = _create_beside(dest)
        try:
            with os.fdopen(fd, "wb") as f:
                torch.save(checkpoint, f)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, dest)
        except BaseException as err:
            tmp.unlink(missing_ok=True)
            # a full disk inside torch.save surfaces as torch's RuntimeError, with the OSError as its context
            cause = _os_error_in(err)
            if cause is None:
                raise
            reason = cause.strerror or str(cause)
            message = f"could not save the checkpoint {str(dest)!r} ({reason}); the file under that name is unchanged"
            raise OSError(cause.errno, message) from err
        _fsync_folder(dest.parent)


_FOUND_BY_LIGHTNING = ("last", "best", "hpc")  # names Lightning resolves itself, not files
_LIGHTNING_KEYS = ("pytorch-lightning_version", "state_dict")
_DEPTH_ANYTHING_PREFIXES = ("pretrained.", "depth_head.", "backbone.embeddings.")  # official and transformers layouts
_DEPTH_ANYTHING_TIP = (
    "Depth Anything V2 weights go to `oasis-dc precompute-mde --weights` (its maps then to --data.relative) or "
    "`oasis-dc convert-weights`"
)


def _what_it_is(ckpt: Any) -> str | None:
    """``None`` for a Lightning checkpoint of ``OASISLitModule``, else what ``ckpt`` is, for the error message."""
    import torch

    if not isinstance(ckpt, dict):
        return f"a pickled {type(ckpt).__name__}, not a checkpoint of `oasis-dc fit`"
    hparams = ckpt.get("hyper_parameters")
    has_spec = isinstance(hparams, dict) and isinstance(hparams.get("model_spec"), dict)
    missing = [k for k in _LIGHTNING_KEYS if k not in ckpt]
    if not missing:
        if has_spec:
            return None
        return (
            "a Lightning checkpoint of another model (no 'model_spec' in its hyper_parameters), not of `oasis-dc fit`"
        )
    tensors = sum(isinstance(v, torch.Tensor) for v in ckpt.values())
    if ckpt and tensors == len(ckpt):
        layout = any(str(k).startswith(_DEPTH_ANYTHING_PREFIXES) for k in ckpt)
        kind = " in the layout of Depth Anything V2 weights" if layout else ""
        lacking = ", ".join(map(repr, missing))
        return (
            f"a state dict of {tensors} tensor{'s' * (tensors != 1)}{kind}, without Lightning's keys ({lacking}): not "
            f"a checkpoint of `oasis-dc fit`; {_DEPTH_ANYTHING_TIP}"
        )
    keys = sorted(map(str, ckpt))
    shown = ", ".join(map(repr, keys[:5])) + (", ..." if len(keys) > 5 else "")
    if has_spec:
        return (
            f"OASIS-DC weights without Lightning's keys ({', '.join(map(repr, missing))}), so not saved by `oasis-dc "
            "fit`'s Trainer: `oasis-dc complete --checkpoint` and `evaluate` read it, --ckpt_path cannot resume from it"
        )
    return (
        f"a dict of {len(keys)} entries ({shown or 'empty'}) without Lightning's keys: no checkpoint of `oasis-dc fit`"
    )


def check_ckpt_path(value: str | os.PathLike | None) -> None:
    """Refuse a ``--ckpt_path`` that is not a checkpoint of ``oasis-dc fit``, before any Trainer is built.

    Lightning would read it only once the Trainer runs (so after a ``version_N`` folder was made) and report a
    Depth Anything state dict as ``KeyError: 'pytorch-lightning_version'``, and a corrupt file with torch's advice to
    load it unsafely. This reads the file as :func:`~lightning_app.module.load_checkpoint` does (weights only, sizes
    checked first), says what it is when it is not a checkpoint of ``oasis-dc fit``, and runs the checks of
    ``load_checkpoint`` on that same read (its weights fit this ``oasis-dc``). ``None`` and the names Lightning
    resolves itself (``last``, ``best``, ``hpc``, ``registry...``, a URL) pass unchecked.

    Args:
        value: the ``--ckpt_path`` of ``fit``, ``validate``, ``test`` or ``predict``.

    Raises:
        FileNotFoundError: if ``value`` names no file.
        ValueError: if the file is not a readable PyTorch checkpoint, not a Lightning checkpoint of
            ``OASISLitModule`` (a Depth Anything V2 state dict, say), or its weights do not fit; the message names
            ``--ckpt_path`` and the file.

    """
    if value is None or os.fspath(value) == "":
        return
    text = os.fspath(value)
    path = Path(text)
    if not path.exists() and (text in _FOUND_BY_LIGHTNING or text.startswith("registry") or "://" in text):
        return
    if not path.is_file():
        raise FileNotFoundError(
            f"--ckpt_path {text!r} does not exist or is not a file; expected a checkpoint of `oasis-dc fit` "
            "(<trainer.default_root_dir>/lightning_logs/version_N/checkpoints/last.ckpt)."
        )
    if path.stat().st_size == 0:
        raise ValueError(
            f"--ckpt_path {text!r} is an empty file (0 bytes: an interrupted copy or save?); expected a checkpoint of "
            "`oasis-dc fit`."
        )
    from lightning_app.module import _check_read, _read_checkpoint

    try:  # the reader of load_checkpoint: never torch's weights_only=False advice, never code from the file
        ckpt, source = _read_checkpoint(path)
    except ValueError as err:  # CheckpointError: too large, unreadable or a pickle asking for code; names the file
        raise ValueError(f"--ckpt_path: {err}; expected a checkpoint of `oasis-dc fit`.") from None
    what = _what_it_is(ckpt)
    if what is not None:
        raise ValueError(f"--ckpt_path {text!r} is {what}.")
    try:
        _check_read(ckpt, source)  # load_checkpoint's checks on the same read: the weights fit this oasis-dc
    except ValueError as err:
        raise ValueError(f"--ckpt_path: {err}") from None
