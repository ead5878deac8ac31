"""``check_data_paths``: refuse a dataset path that is missing or lacks its layout, before a Trainer exists.

The datasets check their folders only when a stage is set up, which under a Trainer is after its run folder
(``lightning_logs/version_N``) exists. ``oasis-dc fit``, ``validate``, ``test``, ``predict`` and ``fewshot`` call
:func:`check_data_paths` once their options are parsed, with the stages the command reads (:func:`stages_read`),
so a wrong ``--data.root`` is one line naming the option and the missing folder, and no empty run folder is left.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["check_data_paths", "stages_read"]

# the split each stage reads when the dataset has splits (DepthFolder has none: one folder per stage)
DEFAULT_SPLITS = {
    "kitti": {"train": "train", "val": "val_selection_cropped", "test": "val_selection_cropped", "predict": "test"},
    "nyu": {"train": "train", "val": "test", "test": "test", "predict": "test"},
    "synthetic": {"train": "train", "val": "val", "test": "test", "predict": "test"},
}

_ROOTS = {
    "kitti": ("a folder", "the KITTI depth root, the folder holding data_depth_velodyne/, data_depth_annotated/ "
              "and/or depth_selection/"),
    "nyu": ("a path", "nyu_depth_v2_labeled.mat, a folder holding it, or the root of the .h5 layout"),
    "folder": ("a folder", "a folder holding {rgb_dir}/ and {sparse_dir}/"),
}  # fmt: skip
"""What ``root`` must be per dataset: a folder or any existing path, and the words that say what it holds."""

_STAGES = ("train", "val", "test", "predict")


def _shown_path(value: Any) -> str:
    return repr(os.fspath(value)) if isinstance(value, str | os.PathLike) else repr(value)


def stages_read(command: str | None, shots: int | None = None, one_sequence: bool = False) -> tuple[str, ...]:
    """The stages of the dataset a command reads, as the DataModule sets them up.

    ``fit`` reads ``train``, and ``val`` only when it trains on the whole split (a few-shot run selects its model on
    held-out training frames); ``validate``, ``test`` and ``predict`` read their own stage; ``fewshot`` (``None``)
    fits and tests.

    Examples:
        >>> stages_read("fit"), stages_read("fit", shots=10), stages_read(None, shots=10)
        (('train', 'val'), ('train',), ('train', 'test'))

    """
    fit = ("train",) if shots is not None or one_sequence else ("train", "val")
    reads = {"fit": fit, "validate": ("val",), "test": ("test",), "predict": ("predict",), None: (*fit, "test")}
    return reads.get(command, ())


def check_held_out(
    root: str | os.PathLike, splits: dict[str, str] | None, stages: Sequence[str], prefix: str = "--data."
) -> None:
    """Refuse a ``folder`` dataset whose training frames a scoring stage of the same run would read.

    Without ``splits`` every stage of a ``DepthFolder`` reads ``root``: a run that trains on it and validates (a
    fit on the whole folder) or tests (``oasis-dc fewshot``) on it would score the frames it trained on. A few-shot
    fit alone validates on its subset's held-out frames, which never enter training, and passes.

    Args:
        root: ``data.root``.
        splits: ``data.splits`` (the folder of each stage; a stage without one reads ``root``).
        stages: the stages the run reads (:func:`stages_read`).
        prefix: how the options are spelt in the message.

    Raises:
        ValueError: naming ``splits``, the stage and the folder both read.

    Examples:
        >>> check_held_out("data/mine", None, ("train",))  # a few-shot fit: its held-out frames validate
        >>> check_held_out("data/mine", {"test": "data/mine_test"}, ("train", "test"))
        >>> check_held_out("data/mine", None, ("train", "test"))  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: --data.splits: the test stage would read the training folder 'data/mine', so it would score ...

    """
    splits = dict(splits or {})
    if "train" not in stages:
        return
    train = Path(os.fspath(splits.get("train", root))).expanduser().resolve()
    for stage in ("val", "test"):
        folder = splits.get(stage, root)
        if stage in stages and Path(os.fspath(folder)).expanduser().resolve() == train:
            raise ValueError(
                f"{prefix}splits: the {stage} stage would read the training folder {os.fspath(folder)!r}, so it would "
                f"score the frames this run trains on; give the {stage} frames a folder of their own "
                f"({prefix}splits='{{{stage}: <folder>}}', or {{train: ..., {stage}: ...}})."
            )


def _layout(dataset: str, root: Path, stage: str, args: dict, splits: dict, prefix: str) -> list[tuple[str, Path]]:
    """The sub-folders ``stage`` reads first, each with the option that names it (for the message)."""
    from oasis_modules.data import DepthFolder, KITTIDepthCompletion

    if dataset == "folder":
        folder = Path(os.fspath(splits.get(stage, root))).expanduser()
        subs = DepthFolder.layout_folders(folder, args.get("rgb_dir", "rgb"), args.get("sparse_dir", "sparse"))
        return list(zip(("rgb_dir", "sparse_dir"), subs, strict=True))
    split = {**DEFAULT_SPLITS.get(dataset, {}), **splits}[stage]
    try:
        subs = KITTIDepthCompletion.split_folders(root, split)
    except ValueError as err:  # a split that is none of KITTI's: name the option that chose it
        raise ValueError(f"{prefix}splits.{stage} {split!r}: {err}") from None
    return [("", sub) for sub in subs]


def _check_exists(option: str, value: Any, kind: str, what: str) -> None:
    path = Path(os.fspath(value)).expanduser()
    if not path.exists():
        raise FileNotFoundError(f"{option} {_shown_path(value)} does not exist; expected {what}.")
    if kind == "a folder" and not path.is_dir():
        raise FileNotFoundError(f"{option} {_shown_path(value)} is a file, not a folder; expected {what}.")


def _check_layout(
    dataset: str, root: Any, stage: str, args: dict, splits: dict, prefix: str, option: str, given: Any, holds: str
) -> None:
    """Raise ``FileNotFoundError`` naming ``option`` if a sub-folder that ``stage`` reads is missing."""
    folder = Path(os.fspath(given)).expanduser()
    for arg, sub in _layout(dataset, Path(os.fspath(root)).expanduser(), stage, args, splits, prefix):
        if sub.is_dir():
            continue
        of = f" (split {splits.get(stage, DEFAULT_SPLITS[dataset][stage])!r})" if dataset == "kitti" else ""
        if sub.is_relative_to(folder):
            raise FileNotFoundError(
                f"{prefix}{option} {_shown_path(given)} has no {sub.relative_to(folder).as_posix()}/ folder, "
                f"which the {stage} stage reads{of}; expected {holds}."
            )
        raise FileNotFoundError(  # an absolute rgb_dir / sparse_dir: it names the folder itself
            f"{prefix}dataset_args.{arg} {_shown_path(args[arg])} does not exist, and the {stage} stage reads it."
        )


def check_data_paths(
    dataset: str,
    root: str | os.PathLike | None,
    relative: str | os.PathLike | None = None,
    dataset_args: dict[str, Any] | None = None,
    splits: dict[str, str] | None = None,
    prefix: str = "--data.",
    stages: Sequence[str] = (),
) -> None:
    """Refuse a missing dataset root or relative-map folder, or a root without its layout, naming the option.

    Checked: ``root`` (required and present for every dataset but ``synthetic``, a folder but for ``nyu``'s ``.mat``
    file), ``relative`` (a folder of maps), KITTI's ``dataset_args.raw_root`` and the per-stage folders of
    ``dataset: folder`` (``splits``). With ``stages``, only the paths those stages read (a few-shot ``fit`` reads no
    validation split), and for each stage also the sub-folders it reads first (``rgb_dir/`` and ``sparse_dir/`` of
    its ``DepthFolder``; ``data_depth_velodyne/<split>`` and ``data_depth_annotated/<split>`` or
    ``depth_selection/...`` of KITTI, :meth:`~oasis_modules.data.KITTIDepthCompletion.split_folders`) and its
    relative maps (``relative``, or a ``DepthFolder``'s own ``relative/``); a ``DepthFolder``'s name patterns are
    checked too. A ``splits`` key that is no stage is refused (the DataModule would read the root instead).

    Args:
        dataset: ``data.dataset``.
        root: ``data.root``.
        relative: ``data.relative``.
        dataset_args: ``data.dataset_args``.
        splits: ``data.splits``.
        prefix: how the options are spelt in the message (``"--data."`` on the command line, ``""`` in Python).
        stages: the stages to be read (:func:`stages_read`); ``()`` checks the paths only, not their layout.

    Raises:
        FileNotFoundError: for a path that does not exist, is not a folder where one is expected, or lacks a
            sub-folder a stage reads; the message names the option, what it should hold and the value given.
        ValueError: for a stage or a ``splits`` key that is none of ``train``, ``val``, ``test``, ``predict``, a
            KITTI split that is not one of its splits, or a bad name pattern.

    Examples:
        >>> import tempfile
        >>> root = tempfile.mkdtemp()
        >>> check_data_paths("folder", root)  # the folder exists: its layout is checked only for stages
        >>> check_data_paths("folder", root, stages=("train",))  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        FileNotFoundError: --data.root '...' has no rgb/ folder, which the train stage reads; expected a folder ...

    """
    if dataset == "synthetic" or dataset not in _ROOTS:
        return
    args, splits = dict(dataset_args or {}), dict(splits or {})
    kind, holds = _ROOTS[dataset]
    holds = holds.format(rgb_dir=args.get("rgb_dir", "rgb"), sparse_dir=args.get("sparse_dir", "sparse"))
    if root is None:
        raise FileNotFoundError(f"{prefix}root is required for dataset {dataset!r}: expected {holds}; got none.")
    unknown = sorted(set(splits) - set(_STAGES))
    if unknown:  # the DataModule would ignore it and read the root instead: a typo must not go unnoticed
        raise ValueError(f"{prefix}splits has {unknown[0]!r}, which is no stage; the stages are {_STAGES}.")
    bad = [stage for stage in stages if stage not in _STAGES]
    if bad:
        raise ValueError(f"stages must be among {_STAGES}, got {bad[0]!r}.")
    # what is read: every path given when no stage is named; else the paths of the stages named (a folder's
    # stage without its own split reads the root, KITTI's and NYU's stages always do)
    read = [stage for stage in stages if not (dataset == "folder" and stage in splits)]
    if not stages or read:
        _check_exists(f"{prefix}root", root, kind, holds)
    if relative is not None:
        _check_exists(f"{prefix}relative", relative, "a folder", "a folder of relative maps (oasis-dc precompute-mde)")
    if dataset == "kitti" and args.get("raw_root") is not None:
        _check_exists(f"{prefix}dataset_args.raw_root", args["raw_root"], "a folder", "the folder of the raw <date>/")
    if dataset == "folder":
        for stage, folder in splits.items():
            if not stages or stage in stages:
                _check_exists(f"{prefix}splits.{stage}", folder, "a folder", f"the {stage} folder, as {prefix}root")
        from oasis_modules.data.folder import check_name_pattern

        for key in ("rgb_glob", "sparse_glob", "gt_glob"):
            check_name_pattern(args.get(key), f"{prefix}dataset_args.{key}")
    for stage in stages:
        own = dataset == "folder" and stage in splits
        option, given = (f"splits.{stage}", splits[stage]) if own else ("root", root)
        if dataset != "nyu":  # nyu: one file, or the .h5 layout; the dataset says which, and what is missing
            _check_layout(dataset, root, stage, args, splits, prefix, option, given, holds)
        folder = Path(os.fspath(given)).expanduser()
        if relative is None and not (dataset == "folder" and (folder / "relative").is_dir()):
            where = f", or put them in {_shown_path(os.fspath(folder / 'relative'))}" if dataset == "folder" else ""
            raise FileNotFoundError(
                f"the {stage} stage reads a relative map per frame, and none is given: pass {prefix}relative, a folder "
                f"of maps from `oasis-dc precompute-mde`{where}."
            )
    if dataset == "folder":  # the paths are there: does a scoring stage read the training frames?
        check_held_out(root, splits, stages, prefix)
