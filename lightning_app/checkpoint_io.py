"""Checkpoints of ``oasis-dc fit``: saved atomically, read safely, checked, loaded, and described when they are not.

* **Save**: :class:`AtomicCheckpointIO`, the Trainer's checkpoint plugin. Lightning's
  :class:`~lightning.pytorch.plugins.io.TorchCheckpointIO` writes through an ``fsspec`` transaction whose temporary
  file lies in the system's temporary folder, then moves it; across filesystems that move is a copy, and a full disk
  leaves a truncated ``last.ckpt`` under a valid name. This plugin writes a temporary file in the checkpoint's own
  folder, fsyncs it and ``os.replace``-s it onto the name: a reader sees the old file or the new one, never part of
  one. A save also removes the temporary files a killed run left in that folder, as the map writers do
  (:func:`~oasis_modules._files.remove_stale_temporaries`).
* **Read**: :func:`read_checkpoint`, the reader of the monocular weights (:func:`~oasis_modules.mde.read_state_dict`):
  the archive's declared size first, then ``torch.load(weights_only=True)``, so a pickle that asks for code is refused
  and nothing in it runs.
* **Check**: :func:`check_read` (a checkpoint already read) and :func:`check_checkpoint` (a file): an OASIS-DC
  checkpoint, finite weights and training state, weights that fit the architecture it records.
* **Load**: :func:`load_checkpoint`, the :class:`~lightning_app.module.OASISLitModule` of a file, every check passed.
* **Describe**: :func:`describe_checkpoint`, what a file read is when it is no checkpoint of ``oasis-dc fit`` (a
  Depth Anything V2 state dict, another model's Lightning checkpoint, ...), for :func:`check_ckpt_path`, the check of
  ``--ckpt_path``.

The command line (:mod:`lightning_app.commands`), the fine-tuning recipe (:mod:`lightning_app.recipe`) and the
callbacks (:mod:`lightning_app.callbacks`) read and write checkpoints through this module only.
"""

from __future__ import annotations

import inspect
import math
import os
from pathlib import Path
from typing import Any

import torch
from lightning.fabric.utilities.cloud_io import _is_local_file_protocol
from lightning.fabric.utilities.types import _PATH
from lightning.pytorch.plugins.io import TorchCheckpointIO
from torch import nn

from lightning_app.module import OASISLitModule
from oasis_modules._files import atomic_write, remove_stale_temporaries
from oasis_modules.mde import CheckpointError
from oasis_modules.mde.reading import (
    check_declared_size,
    check_finite_weights,
    check_weight_dtypes,
    safe_torch_load,
)

__all__ = [
    "AtomicCheckpointIO",
    "check_checkpoint",
    "check_ckpt_path",
    "check_read",
    "describe_checkpoint",
    "load_checkpoint",
    "read_checkpoint",
]


# ------------------------------------------------------------------------------------------------------------ save
def _sweep_stale(folder: Path, swept: set[Path]) -> None:
    """Remove our stale temporaries in ``folder`` and, once per run root, in its sibling runs' checkpoint folders.

    Lightning saves a new run into a new ``<root>/lightning_logs/version_N/checkpoints``; a save killed in an
    earlier run left its temporary in ``version_M/checkpoints``, which no later save would visit. So the first save
    into a ``checkpoints`` folder two levels under a root also sweeps ``<root>/*/checkpoints``. Only our own
    temporaries older than the age limit go (:func:`~oasis_modules._files.remove_stale_temporaries`).
    """
    remove_stale_temporaries(folder)  # left by a run killed during a save; never raises
    if folder.name != "checkpoints":
        return
    root = folder.parent.parent
    if root in swept:
        return
    swept.add(root)
    for sibling in root.glob("*/checkpoints"):
        if sibling != folder and sibling.is_dir():
            remove_stale_temporaries(sibling)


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
        try:  # the package's one atomic writer: a temporary file beside dest, fsynced, renamed, the folder fsynced
            atomic_write(dest, lambda f: torch.save(checkpoint, f))
        except BaseException as err:
            # a full disk inside torch.save surfaces as torch's RuntimeError, with the OSError as its context
            cause = _os_error_in(err)
            if cause is None:
                raise
            reason = cause.strerror or str(cause)
            message = f"could not save the checkpoint {str(dest)!r} ({reason}); the file under that name is unchanged"
            raise OSError(cause.errno, message) from err


# ------------------------------------------------------------------------------------------------------------ read
def _source(path: str | os.PathLike) -> str:
    """How messages name a checkpoint file: ``checkpoint '<path>'``."""
    return f"checkpoint {str(Path(path))!r}"


def read_checkpoint(path: str | os.PathLike) -> Any:
    """Read the file ``path`` safely, without checking what it holds.

    The archive's declared size is checked before it is inflated, then the file is read with
    ``torch.load(weights_only=True)`` on the CPU: tensors and plain containers only, so a pickle that asks for
    anything else is refused, naming what it asked for, and nothing in it runs.

    Args:
        path: the file.

    Returns:
        The object the file holds (a dict for a checkpoint), its tensors on the CPU.

    Raises:
        FileNotFoundError: if ``path`` is not a file.
        CheckpointError: (a ``ValueError``) if the file declares more data than a checkpoint may hold, is not a
            readable ``torch.save`` file, or asks for code; the message names the file.

    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {str(path)!r} does not exist or is not a file.")
    check_declared_size(path)  # an archive that would inflate to gigabytes, before it is read
    return safe_torch_load(path)


# -------------------------------------------------------------------------------------------------------- describe
_LIGHTNING_KEYS = ("pytorch-lightning_version", "state_dict")
_DEPTH_ANYTHING_PREFIXES = ("pretrained.", "depth_head.", "backbone.embeddings.")  # official and transformers layouts
_DEPTH_ANYTHING_TIP = (
    "Depth Anything V2 weights go to `oasis-dc precompute-mde --weights` (its maps then to --data.relative) or "
    "`oasis-dc convert-weights`"
)


def describe_checkpoint(ckpt: Any) -> str | None:
    """What an object read by :func:`read_checkpoint` is, when it is no Lightning checkpoint of ``oasis-dc fit``.

    Args:
        ckpt: the object read.

    Returns:
        ``None`` for a Lightning checkpoint with a ``model_spec`` in its hyper-parameters; else a phrase for an error
        message (``a state dict of 12 tensors in the layout of Depth Anything V2 weights, ...``), with where such a
        file goes when it has a use.

    Examples:
        >>> describe_checkpoint({"pytorch-lightning_version": "2.5", "state_dict": {},
        ...                      "hyper_parameters": {"model_spec": {}}}) is None
        True
        >>> describe_checkpoint([1, 2])
        'a pickled list, not a checkpoint of `oasis-dc fit`'

    """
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


# ----------------------------------------------------------------------------------------------------------- check
_SHOWN_KEYS = 5  # keys named in a "does not fit" message


def _keys(keys: list[str], quote: bool = True) -> str:
    """The first :data:`_SHOWN_KEYS` of ``keys``, and how many more there are."""
    shown = ", ".join(map(repr, keys[:_SHOWN_KEYS]) if quote else keys[:_SHOWN_KEYS])
    return shown + (f" and {len(keys) - _SHOWN_KEYS} more" if len(keys) > _SHOWN_KEYS else "")


def _check_fit(module: nn.Module, state_dict: dict, source: str) -> None:
    """Refuse a state dict whose keys or shapes are not those of ``module``, naming the keys (nothing is loaded)."""
    expected = module.state_dict()
    missing = [k for k in expected if k not in state_dict]
    unexpected = [k for k in state_dict if k not in expected]
    shapes = [
        f"{k!r} (the checkpoint's {tuple(state_dict[k].shape)}, this model's {tuple(v.shape)})"
        for k, v in expected.items()
        if k in state_dict and tuple(state_dict[k].shape) != tuple(v.shape)
    ]
    problems = []
    if missing:
        problems.append(f"{len(missing)} missing key(s): {_keys(missing)}")
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected key(s): {_keys(unexpected)}")
    if shapes:
        problems.append(f"{len(shapes)} tensor(s) of another shape: {_keys(shapes, quote=False)}")
    if problems:
        raise ValueError(f"{source} does not fit this oasis-dc: {'; '.join(problems)}.")
    check_weight_dtypes(expected, state_dict, source)  # an int64 or bool weight would be cast silently


def _tensor_bad(t: torch.Tensor) -> str | None:
    """A short description of the non-finite values of a floating tensor, or None when all are finite."""
    if not t.is_floating_point() or t.numel() == 0:
        return None
    wide = t if t.element_size() > 1 else t.float()  # float8 lacks some kernels
    if bool(torch.isfinite(wide).all()):
        return None
    nan, inf = int(torch.isnan(wide).sum()), int(torch.isinf(wide).sum())
    return f"{t.numel()} values: " + ", ".join([f"{nan} NaN"] * bool(nan) + [f"{inf} inf"] * bool(inf))


def _float_bad(v: float) -> str | None:
    """``the value inf`` for a non-finite float, or None."""
    return None if math.isfinite(v) else f"the value {v!r}"


def _walk_bad(obj: Any, where: str, bad: list[str], floats: bool) -> None:
    """Collect ``where`` names of non-finite tensors (and Python floats when ``floats``) inside ``obj``."""
    if isinstance(obj, torch.Tensor):
        why = _tensor_bad(obj)
    elif floats and isinstance(obj, float):
        why = _float_bad(obj)
    elif isinstance(obj, dict):
        for k, v in obj.items():
            _walk_bad(v, f"{where}, {k}" if where else str(k), bad, floats)
        return
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            _walk_bad(v, f"{where}[{i}]", bad, floats)
        return
    else:
        return
    if why is not None:
        bad.append(f"{where} ({why})")


def _bad_optimizer_state(opt: Any, i: int, bad: list[str]) -> None:
    """Collect the non-finite entries of the ``i``-th optimiser state: its tensors, its groups' numbers."""
    if not isinstance(opt, dict):
        return
    state = opt.get("state")
    if isinstance(state, dict):
        for param, entries in state.items():
            _walk_bad(entries, f"optimizer_states[{i}] state of parameter {param}", bad, floats=False)
    groups = opt.get("param_groups")
    if isinstance(groups, (list, tuple)):
        for j, group in enumerate(groups):
            if isinstance(group, dict):
                group = {k: v for k, v in group.items() if k != "params"}
            _walk_bad(group, f"optimizer_states[{i}] param_groups[{j}]", bad, floats=True)


def _check_training_state(ckpt: dict, source: str) -> None:
    """Refuse optimiser or scheduler states with a NaN or an inf, which a resumed step would write into the weights.

    Every floating tensor of ``optimizer_states`` (Adam's ``exp_avg``, ``exp_avg_sq``, ``step``, ...) and of
    ``lr_schedulers`` must be finite, and so must the numbers of the optimiser's ``param_groups`` (``lr``, ``betas``,
    ``eps``, ``weight_decay``). A scheduler's Python floats are not checked: ``ReduceLROnPlateau`` starts from
    ``best=inf``.
    """
    bad: list[str] = []
    optimizers = ckpt.get("optimizer_states")
    if isinstance(optimizers, (list, tuple)):
        for i, opt in enumerate(optimizers):
            _bad_optimizer_state(opt, i, bad)
    schedulers = ckpt.get("lr_schedulers")
    if isinstance(schedulers, (list, tuple)):
        for i, sched in enumerate(schedulers):
            _walk_bad(sched, f"lr_schedulers[{i}]", bad, floats=False)
    if bad:
        more = f"; and {len(bad) - _SHOWN_KEYS} more" if len(bad) > _SHOWN_KEYS else ""
        shown = "; ".join(bad[:_SHOWN_KEYS]) + more
        raise CheckpointError(
            f"{source} is corrupt: its training state holds values that are not finite (expected finite optimiser "
            f"and scheduler state; a resumed step would write NaN into the weights): {shown}. The file is damaged or "
            "its run diverged; resume from an earlier checkpoint."
        )


def _checked_contents(ckpt: Any, source: str) -> tuple[dict, dict, dict]:
    """The hyper-parameters, model spec and state dict of an OASIS-DC checkpoint; ``ValueError`` for anything else."""
    hparams = ckpt.get("hyper_parameters") if isinstance(ckpt, dict) else None
    spec = hparams.get("model_spec") if isinstance(hparams, dict) else None
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt or not isinstance(spec, dict):
        found = sorted(ckpt)[:6] if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(
            f"{source} is not an OASIS-DC checkpoint from `oasis-dc fit` (expected 'state_dict' and "
            f"'hyper_parameters' with a 'model_spec'; found {found}). Depth Anything V2 weights are the monocular "
            "model: `oasis-dc complete --weights`, `oasis-dc precompute-mde --weights`."
        )
    state_dict = ckpt["state_dict"]
    if not isinstance(state_dict, dict):
        raise ValueError(f"{source}: its 'state_dict' must be a dict of tensors, got {type(state_dict).__name__}.")
    not_tensors = [str(k) for k, v in state_dict.items() if not isinstance(v, torch.Tensor)]
    if not_tensors:
        raise ValueError(f"{source}: its 'state_dict' holds {len(not_tensors)} entries that are not tensors: "
                         f"{_keys(not_tensors)}.")  # fmt: skip
    return dict(hparams), spec, state_dict


def _first_lines(err: BaseException) -> str:
    """The reason of a refused ``load_state_dict``: the lines after torch's ``Error(s) in loading ...`` line."""
    lines = [line.strip() for line in str(err).strip().splitlines() if line.strip()]
    return "; ".join(lines[1:4] if len(lines) > 1 else lines)


def check_read(ckpt: Any, path: str | os.PathLike) -> OASISLitModule:
    """The checks of :func:`check_checkpoint` on a checkpoint already read by :func:`read_checkpoint`.

    Args:
        ckpt: the object read from ``path``.
        path: the file it was read from, named in the messages.

    Returns:
        The :class:`~lightning_app.module.OASISLitModule` of the architecture the checkpoint records, its weights
        loaded (in training mode, on the CPU).

    Raises:
        ValueError: if ``ckpt`` is not an OASIS-DC checkpoint, its weights or training state are not finite
            (:class:`~oasis_modules.mde.CheckpointError`), or its weights do not fit its architecture; the message
            names the file.

    """
    source = _source(path)
    hparams, spec, state_dict = _checked_contents(ckpt, source)
    check_finite_weights(state_dict, source)  # NaN, inf or bit-flipped (beyond 1e10) weights, naming the keys
    _check_training_state(ckpt, source)  # NaN or inf in Adam's moments: a resumed step would poison the weights
    known = set(inspect.signature(OASISLitModule.__init__).parameters) - {"self", "model", "model_spec"}
    try:  # the CLI saves its own bookkeeping (``_instantiator``, ...) beside the module's arguments
        module = OASISLitModule(**{k: v for k, v in hparams.items() if k in known}, model_spec=spec)
    except (TypeError, ValueError, RuntimeError, KeyError) as err:
        first = str(err).strip().splitlines()[0]
        raise ValueError(f"{source} does not fit this oasis-dc: {first}") from None
    _check_fit(module, state_dict, source)
    try:
        module.load_state_dict(state_dict)
    except (TypeError, ValueError, RuntimeError, KeyError) as err:
        raise ValueError(f"{source} does not fit this oasis-dc: {_first_lines(err)}") from None
    return module


def check_checkpoint(path: str | os.PathLike) -> dict:
    """Check a checkpoint of ``oasis-dc fit`` as :func:`load_checkpoint` does; return it as read.

    For callers that hand the file to Lightning afterwards: every check of :func:`load_checkpoint` runs, in one read
    of the file, before anything else happens.

    * the file exists; its archive does not declare gigabytes (refused before it is inflated);
    * it is read with ``torch.load(weights_only=True)``: a pickle that asks for code is refused and nothing runs;
    * it is an OASIS-DC checkpoint (``state_dict``, ``hyper_parameters`` with a ``model_spec``), not a Depth
      Anything V2 state dict;
    * every weight is finite and within ±1e10 (a NaN, an inf, a bit flip in an exponent), naming the bad keys;
    * every floating tensor of the optimiser and scheduler states (Adam's ``exp_avg``, ...) and every number of the
      optimiser's ``param_groups`` is finite, naming the state key (a resumed step would write NaN into the weights);
    * the weights fit the architecture the checkpoint records: the missing, unexpected and reshaped keys are named.

    Args:
        path: the checkpoint file.

    Returns:
        The checkpoint dict (``state_dict``, ``hyper_parameters``, and Lightning's entries when it has them), its
        tensors on the CPU.

    Raises:
        FileNotFoundError: if ``path`` is not a file.
        ValueError: if any check fails (:class:`~oasis_modules.mde.CheckpointError`, a ``ValueError``, for an
            unreadable, unsafe, oversized or corrupt file); the message names the file.

    """
    ckpt = read_checkpoint(path)
    check_read(ckpt, path)
    return ckpt


# ------------------------------------------------------------------------------------------------------------ load
def load_checkpoint(path: str | os.PathLike) -> OASISLitModule:
    """An :class:`~lightning_app.module.OASISLitModule` from a checkpoint of ``oasis-dc fit``, in eval mode on the CPU.

    The file is read by :func:`read_checkpoint` (the monocular weights' reader: sizes first, then
    ``torch.load(weights_only=True)``, so nothing in it runs) and checked by :func:`check_read`: non-finite or
    bit-flipped weights, and a NaN or an inf in the optimiser or scheduler state (a damaged file, or a diverged run),
    are refused naming the keys, and weights that do not fit name the missing, unexpected or reshaped keys.

    Args:
        path: the checkpoint file.

    Returns:
        The module, its weights loaded, in eval mode.

    Raises:
        FileNotFoundError: if ``path`` is not a file.
        ValueError: if it is not a readable torch file, or not an OASIS-DC checkpoint (a Depth Anything V2 checkpoint,
            say), or its weights are not finite or do not fit its architecture; the message names the file.

    """
    return check_read(read_checkpoint(path), path).eval()


# ------------------------------------------------------------------------------------------------------ ckpt_path
_FOUND_BY_LIGHTNING = ("last", "best", "hpc")  # names Lightning resolves itself, not files


def check_ckpt_path(value: str | os.PathLike | None) -> None:
    """Refuse a ``--ckpt_path`` that is not a checkpoint of ``oasis-dc fit``, before any Trainer is built.

    Lightning would read it only once the Trainer runs (so after a ``version_N`` folder was made) and report a
    Depth Anything state dict as ``KeyError: 'pytorch-lightning_version'``, and a corrupt file with torch's advice to
    load it unsafely. This reads the file with :func:`read_checkpoint`, says what it is when it is not a checkpoint
    of ``oasis-dc fit`` (:func:`describe_checkpoint`), and runs :func:`check_read` on that same read (its weights fit
    this ``oasis-dc``). ``None`` and the names Lightning resolves itself (``last``, ``best``, ``hpc``,
    ``registry...``, a URL) pass unchecked.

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
    try:  # never torch's weights_only=False advice, never code from the file
        ckpt = read_checkpoint(path)
    except ValueError as err:  # CheckpointError: too large, unreadable or a pickle asking for code; names the file
        raise ValueError(f"--ckpt_path: {err}; expected a checkpoint of `oasis-dc fit`.") from None
    what = describe_checkpoint(ckpt)
    if what is not None:
        raise ValueError(f"--ckpt_path {text!r} is {what}.")
    try:
        check_read(ckpt, path)
    except ValueError as err:
        raise ValueError(f"--ckpt_path: {err}") from None
