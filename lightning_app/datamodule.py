"""``DepthCompletionDataModule``: the datasets of :mod:`oasis_modules.data` and their few-shot subsets for Lightning."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Literal, TypedDict, Union

import lightning.pytorch as pl
from jsonargparse.typing import NonNegativeInt, PositiveInt
from torch.utils.data import DataLoader, Dataset, RandomSampler, Subset

from lightning_app.data_paths import DEFAULT_SPLITS, check_data_paths, check_held_out, stages_read
from oasis_modules.data import (
    DepthFolder,
    KITTIDepthCompletion,
    NYUv2DepthCompletion,
    fewshot_subset,
    one_sequence_subset,
)
from oasis_modules.synthetic import SyntheticDepthCompletion

__all__ = ["DATASETS", "DATASET_ARGS", "DepthCompletionDataModule", "check_data_paths", "check_dataset_args"]

DATASETS = {
    "kitti": KITTIDepthCompletion,
    "nyu": NYUv2DepthCompletion,
    "folder": DepthFolder,
    "synthetic": SyntheticDepthCompletion,
}


class SyntheticArgs(TypedDict, total=False):
    """``dataset_args`` of ``dataset: synthetic`` (:class:`~oasis_modules.synthetic.SyntheticDepthCompletion`)."""

    kind: Literal["street", "indoor"]
    size: int
    height: int | None
    width: int | None
    beams: int | None
    azimuth_step: float | None
    num_samples: int
    strength: float
    seed: int
    cache: int
    gt_coverage: str | None


class KITTIArgs(TypedDict, total=False):
    """``dataset_args`` of ``dataset: kitti`` (:class:`~oasis_modules.data.KITTIDepthCompletion`)."""

    raw_root: str | None
    cameras: list[str]
    crop_size: tuple[int, int] | None
    lidar_lines: int | None
    lidar_to_camera: list[list[float]] | None
    anchor_filter: bool | dict | None


class NYUArgs(TypedDict, total=False):
    """``dataset_args`` of ``dataset: nyu`` (:class:`~oasis_modules.data.NYUv2DepthCompletion`)."""

    num_samples: int
    seed: int | None
    center_crop: bool | None
    split_file: str | None
    resolution: str


class FolderArgs(TypedDict, total=False):
    """``dataset_args`` of ``dataset: folder`` (:class:`~oasis_modules.data.DepthFolder`)."""

    depth_scale: float
    gt_depth_scale: float | None
    rgb_dir: str
    sparse_dir: str
    gt_dir: str | None
    intrinsics: str | list[list[float]] | None
    crop_size: tuple[int, int] | None
    crop_mode: Literal["bottom", "center"]
    anchor_filter: bool | dict | None
    rgb_glob: str | None
    sparse_glob: str | None
    gt_glob: str | None


DATASET_ARGS = {"synthetic": SyntheticArgs, "kitti": KITTIArgs, "nyu": NYUArgs, "folder": FolderArgs}
"""The typed dict of each dataset's ``dataset_args`` (what ``--data.dataset_args.help KITTIArgs`` lists)."""
_DEFAULT_NOTES = {("synthetic", "size"): "20 for training, 5 for validation, test and predict"}
"""Defaults that the DataModule sets itself instead of the dataset's signature."""


def _shown_default(value: Any) -> str:
    """A default as the help of jsonargparse shows values: ``null``, ``true``, ``[352, 1216]``, ``street``."""
    import json

    if isinstance(value, str):
        return value
    try:
        return json.dumps(list(value) if isinstance(value, tuple) else value)
    except TypeError:
        return repr(value)


def _key_docs(cls: type) -> dict[str, str]:
    """The descriptions of ``cls``'s ``Args:`` (its class docstring and its ``__init__``'s), one line each."""
    try:
        import docstring_parser
    except ImportError:  # jsonargparse[signatures] brings it; without it the help has no descriptions anyway
        return {}
    docs: dict[str, str] = {}
    for text in (cls.__doc__, cls.__init__.__doc__):
        if text:
            parsed = docstring_parser.parse(text, style=docstring_parser.DocstringStyle.GOOGLE)
            docs.update({p.arg_name: " ".join((p.description or "").split()) for p in parsed.params})
    return docs


def _document_keys(name: str) -> None:
    """Give the typed dict of dataset ``name`` an ``Attributes:`` section: every key's description and default.

    They are read from the dataset class (its docstring's ``Args:`` and its signature's defaults; a description
    that states its default already keeps its words), so the help of ``--data.dataset_args.help KITTIArgs`` says
    what each key does and what it is when left out, and stays in step with the dataset classes.
    """
    import inspect

    typed_dict, cls = DATASET_ARGS[name], DATASETS[name]
    docs = _key_docs(cls)
    params = inspect.signature(cls.__init__).parameters
    lines = []
    for key in typed_dict.__annotations__:
        default = _DEFAULT_NOTES.get((name, key))
        if default is None and key in params and params[key].default is not inspect.Parameter.empty:
            default = _shown_default(params[key].default)
        text = (docs.get(key) or f"the {key} argument of {cls.__name__}").rstrip()
        if default is not None and "default" not in text.lower():  # "image height (default 352 street, ...)"
            text += f" Default: {default}."
        lines.append(f"    {key}: {text}")
    summary = (typed_dict.__doc__ or "").strip().splitlines()[0]
    typed_dict.__doc__ = f"{summary}\n\nAttributes:\n" + "\n".join(lines) + "\n"


for _name in DATASET_ARGS:
    _document_keys(_name)


DatasetArgs = Union[SyntheticArgs, KITTIArgs, NYUArgs, FolderArgs]  # noqa: UP007 - jsonargparse reads the Union
"""What ``dataset_args`` may hold: the CLI refuses a key none of the datasets takes (``hieght``) while it parses,
before anything is built; the DataModule then checks the keys against the chosen dataset."""


def check_dataset_args(cls: type, args: dict[str, Any]) -> None:
    """Refuse keys that ``cls`` does not take, naming the closest one (``hieght``: did you mean ``height``?).

    Args:
        cls: the dataset class (a value of :data:`DATASETS`).
        args: the ``dataset_args`` given for it.

    Raises:
        ValueError: for the first key ``cls`` does not take, with the closest known key and the known keys.

    """
    import difflib
    import inspect

    params = inspect.signature(cls.__init__).parameters
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return
    known = [n for n in params if n not in ("self", "root", "split")]
    for key in args:
        if key not in known:
            close = difflib.get_close_matches(key, known, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ValueError(
                f"dataset_args has {key!r}, which {cls.__name__} does not take{hint}; it takes {sorted(known)}."
            )


class DepthCompletionDataModule(pl.LightningDataModule):
    """Few-shot training, validation, test and prediction loaders over one of the package's datasets.

    Training reads the dataset's training split, or the few-shot subset of it: ``shots`` frames drawn with
    ``subset_seed`` (``shots > 1`` holds 30 % of them out for model selection, which then serves as the validation
    set), or with ``one_sequence=True`` one whole sequence. The subset is written to (and on later runs read from)
    a list file in ``subset_dir``, so every run of a regime and seed sees the same frames. A few-shot run selects its
    model on the held-out frames only; a 1-shot subset has none, so it has no validation and keeps its last
    checkpoint. A run on the whole training split validates on ``val_limit`` frames of the evaluation split.

    Args:
        dataset: ``"kitti"``, ``"nyu"``, ``"folder"`` or ``"synthetic"``.
        root: the dataset root (``DepthFolder``: the training folder; unused for ``"synthetic"``).
        dataset_args: keyword arguments for the dataset class (crop_size, raw_root, depth_scale, kind, size, ...;
            ``--data.dataset_args.help KITTIArgs`` and the others list each dataset's keys).
        relative: the relative-map source every split reads: a folder of precomputed maps or ``None`` (the
            dataset's own, e.g. the synthetic surrogate); see :func:`~oasis_modules.mde.as_relative_source`.
        relative_space: the space of ``relative``'s maps when they do not say it.
        shots: labelled training frames (``None``: the whole training split).
        one_sequence: train on one whole sequence instead (``sequence`` names it; ``None`` draws one).
        sequence: the sequence for ``one_sequence``.
        subset_seed: the seed of the subset draw.
        subset_dir: where the subset list files live (``None``: not written).
        splits: overrides of the split per stage, e.g. ``{"val": "val"}``; for ``"folder"``, the folder per stage.
        val_limit: at most this many validation frames from the evaluation split (``None``: all).
        batch_size: training batch size (evaluation uses 1, so frames of any size can be scored).
        steps_per_epoch: with a value, an epoch is that many training batches drawn at random with replacement
            from the training set, whatever its size (a 1-shot set would otherwise make an epoch of one step).
        num_workers: DataLoader workers.

    """

    def __init__(
        self,
        dataset: Literal["synthetic", "kitti", "nyu", "folder"] = "synthetic",
        root: str | None = None,
        dataset_args: DatasetArgs | None = None,
        relative: str | None = None,
        relative_space: str | None = None,
        shots: PositiveInt | None = None,
        one_sequence: bool = False,
        sequence: str | None = None,
        subset_seed: int = 0,
        subset_dir: str | None = None,
        splits: dict[str, str] | None = None,
        val_limit: int | None = None,
        batch_size: PositiveInt = 1,
        steps_per_epoch: PositiveInt | None = None,
        num_workers: NonNegativeInt = 0,
    ) -> None:
        super().__init__()
        if dataset not in DATASETS:
            raise ValueError(f"dataset must be one of {tuple(DATASETS)}, got {dataset!r}.")
        if dataset != "synthetic" and root is None:
            raise ValueError(f"root is required for dataset={dataset!r}.")
        if shots is not None and one_sequence:
            raise ValueError("give either shots or one_sequence=True, not both.")
        if batch_size < 1:
            raise ValueError(f"batch_size must be positive, got {batch_size!r}.")
        self.save_hyperparameters()
        self.dataset_name = dataset
        self.root = root
        self.dataset_args = dict(dataset_args or {})
        check_dataset_args(DATASETS[dataset], self.dataset_args)  # a typo fails here, before any Trainer starts
        self.relative = relative
        self.relative_space = relative_space
        self.shots, self.one_sequence, self.sequence = shots, one_sequence, sequence
        self.subset_seed, self.subset_dir = subset_seed, subset_dir
        self.splits = {**DEFAULT_SPLITS.get(dataset, {}), **(splits or {})}
        if steps_per_epoch is not None and steps_per_epoch < 1:
            raise ValueError(f"steps_per_epoch must be positive, got {steps_per_epoch!r}.")
        self.val_limit, self.batch_size, self.num_workers = val_limit, batch_size, num_workers
        self.steps_per_epoch = steps_per_epoch
        self.train_set: Dataset | None = None
        self.val_set: Dataset | None = None
        self.test_set: Dataset | None = None
        self.predict_set: Dataset | None = None
        self.subset = None

    # ---------------------------------------------------------------------------------------------- datasets
    def make_dataset(self, stage: str) -> Dataset:
        """The full dataset a stage reads (``"train"``, ``"val"``, ``"test"`` or ``"predict"``)."""
        cls = DATASETS[self.dataset_name]
        kwargs = dict(self.dataset_args)
        if self.dataset_name == "synthetic":
            kwargs.setdefault("size", 20 if stage == "train" else 5)
            return cls(split=self.splits[stage], **kwargs)
        if self.relative is not None:
            kwargs["relative"] = self.relative
        if self.relative_space is not None:
            kwargs["relative_space"] = self.relative_space
        if self.dataset_name == "folder":
            root = self.splits.get(stage, self.root)
            return cls(root, **kwargs)
        return cls(self.root, split=self.splits[stage], **kwargs)

    def _list_file(self) -> Path | None:
        if self.subset_dir is None:
            return None
        regime = f"sequence-{self.sequence or 'drawn'}" if self.one_sequence else f"{self.shots}shot"
        name = f"{self.dataset_name}_{regime}_seed{self.subset_seed}.txt".replace("/", "_")
        os.makedirs(self.subset_dir, exist_ok=True)
        return Path(self.subset_dir) / name

    def _check_held_out(self, stage: str | None) -> None:
        """A ``folder`` dataset: refuse to score the frames this module trains, or trained, on (see ``splits``)."""
        if self.dataset_name != "folder":
            return
        if stage in (None, "fit"):
            reads = stages_read("fit" if stage == "fit" else None, self.shots, self.one_sequence)
        elif stage in ("validate", "test") and self.train_set is not None:
            reads = ("train", "val" if stage == "validate" else "test")
        else:
            return
        check_held_out(self.root, self.splits, reads, prefix="")

    def setup(self, stage: str | None = None) -> None:
        self._check_held_out(stage)
        if stage in (None, "fit"):
            full = self.make_dataset("train")
            held_out = None
            if self.shots is not None:
                self.subset = fewshot_subset(full, self.shots, self.subset_seed, list_file=self._list_file())
            elif self.one_sequence:
                self.subset = one_sequence_subset(full, self.sequence, self.subset_seed, list_file=self._list_file())
            if self.subset is not None:
                self.train_set, held_out = self.subset.train, self.subset.val
            else:
                self.train_set = full
            if self.subset is None:
                self.val_set = self._limited("val")
            else:  # model selection only on the subset's held-out frames, never on the evaluation split
                self.val_set = held_out if held_out is not None and len(held_out) > 0 else None
        if stage == "validate":
            self.val_set = self._limited("val")
        if stage in (None, "test"):
            self.test_set = self.make_dataset("test")
        if stage in (None, "predict"):
            self.predict_set = self.make_dataset("predict")

    def _limited(self, stage: str) -> Dataset:
        ds = self.make_dataset(stage)
        if self.val_limit is not None and len(ds) > self.val_limit:
            ds = Subset(ds, list(range(self.val_limit)))
        return ds

    # ---------------------------------------------------------------------------------------------- loaders
    def _loader(self, ds: Dataset | None, batch_size: int, shuffle: bool, sampler=None) -> DataLoader:
        if ds is None:
            raise RuntimeError("setup() has not prepared this stage's dataset.")
        return DataLoader(
            ds,
            batch_size=batch_size,
            shuffle=shuffle if sampler is None else False,
            sampler=sampler,
            num_workers=self.num_workers,
            persistent_workers=self.num_workers > 0,
            drop_last=False,
        )

    def train_dataloader(self) -> DataLoader:
        if self.steps_per_epoch is None:
            return self._loader(self.train_set, min(self.batch_size, len(self.train_set)), shuffle=True)
        sampler = RandomSampler(self.train_set, replacement=True, num_samples=self.steps_per_epoch * self.batch_size)
        return self._loader(self.train_set, self.batch_size, shuffle=False, sampler=sampler)

    def val_dataloader(self) -> DataLoader | list:
        if self.val_set is None:  # a 1-shot subset has nothing held out: train for the fixed budget, keep the last
            return []
        return self._loader(self.val_set, 1, shuffle=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader(self.test_set, 1, shuffle=False)

    def predict_dataloader(self) -> DataLoader:
        return self._loader(self.predict_set, 1, shuffle=False)
