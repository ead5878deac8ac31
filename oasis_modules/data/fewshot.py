"""Few-shot subsets of a training split: N labelled frames, or one whole sequence, drawn by seed, kept in list files.

A subset is drawn once from the dataset's keys with a seeded ``torch.Generator``, and can be written to a list file;
a later run given the same file reads it instead of drawing, so it trains on exactly the same frames whatever
changed in between (a dataset listed in another order, another torch version). For more than one frame, 30 % of the
subset (rounded, at least one frame) is held out for model selection.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote, unquote

import torch
from torch.utils.data import Dataset, Subset

from oasis_modules.mde.maps_io import atomic_write

__all__ = ["FewShotSplit", "fewshot_subset", "one_sequence_subset", "read_subset_list", "write_subset_list"]

_MAGIC = "# oasis-dc subset list v1"


@dataclass(frozen=True)
class FewShotSplit:
    """A drawn subset: the frames to train on and those held out for model selection.

    Attributes:
        train: the training frames, a :class:`torch.utils.data.Subset` of the dataset.
        val: the held-out frames, or ``None`` (a 1-shot subset, or a 1-frame sequence).
        train_keys: the keys of ``train``, sorted.
        val_keys: the keys of ``val``, sorted (empty without ``val``).
        meta: how it was drawn: ``kind`` (``"fewshot"`` or ``"sequence"``), ``seed``, ``shots`` or ``sequence``.

    """

    train: Subset
    val: Subset | None
    train_keys: tuple[str, ...]
    val_keys: tuple[str, ...]
    meta: dict[str, str]


def _keys_of(dataset: Dataset) -> list[str]:
    keys = getattr(dataset, "keys", None)
    if not isinstance(keys, Sequence) or isinstance(keys, str) or len(keys) != len(dataset):
        raise TypeError(
            f"dataset must have `keys`, one string per sample (as the datasets of oasis_modules.data do); "
            f"{type(dataset).__name__} has none."
        )
    split = getattr(dataset, "split", None)
    if split is not None and split != "train":
        raise ValueError(f"few-shot subsets are drawn from the training split only, got a dataset of split={split!r}.")
    return list(keys)


def _check_seed(seed: object) -> int:
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**32:
        # torch's CPU generator keeps only the low 32 bits of a seed: larger ones would alias smaller ones
        raise ValueError(f"seed must be an integer in [0, 2**32), got {seed!r}.")
    return seed


def _n_val(n: int, val_fraction: float) -> int:
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction!r}.")
    if n < 2 or val_fraction == 0.0:
        return 0
    return min(max(1, round(val_fraction * n)), n - 1)


def write_subset_list(path: str | os.PathLike, train: Sequence[str], val: Sequence[str], meta: dict) -> Path:
    """Write a subset list file atomically: a header of ``name=value`` pairs, then ``train <key>``, ``val <key>`` lines.

    Header values are percent-encoded (a space is ``%20``); keys are written as they are, one per line.

    Examples:
        >>> import tempfile, pathlib
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "subset.txt"
        >>> _ = write_subset_list(path, ["a", "b"], ["c"], {"kind": "fewshot", "shots": 3, "seed": 0})
        >>> print(path.read_text().strip())
        # oasis-dc subset list v1
        # kind=fewshot shots=3 seed=0
        train a
        train b
        val c
        >>> read_subset_list(path)["val"]
        ['c']

    """
    for key in (*train, *val):
        if not key or "\n" in key or key != key.strip():
            raise ValueError(f"a key must be a non-empty line without surrounding spaces, got {key!r}.")
    for k in meta:
        if not str(k).isidentifier():
            raise ValueError(f"a header name must be an identifier, got {k!r}.")
    header = " ".join(f"{k}={quote(str(v), safe='')}" for k, v in meta.items())
    lines = [_MAGIC, f"# {header}", *(f"train {k}" for k in train), *(f"val {k}" for k in val)]
    dest = Path(path)
    dest.parent.mkdir(parents=True, exist_ok=True)
    data = ("\n".join(lines) + "\n").encode()
    return atomic_write(dest, lambda f: f.write(data))


def read_subset_list(path: str | os.PathLike) -> dict:
    """Read a list file of :func:`write_subset_list`: ``{"meta": {...}, "train": [...], "val": [...]}``."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"subset list {str(p)!r} does not exist.")
    lines = p.read_text().splitlines()
    if not lines or lines[0].strip() != _MAGIC:
        raise ValueError(f"{str(p)!r} is not an oasis-dc subset list: its first line must be {_MAGIC!r}.")
    out: dict = {"meta": {}, "train": [], "val": []}
    for n, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        if line.startswith("#"):
            for pair in line[1:].split():
                k, sep, v = pair.partition("=")
                if sep:
                    out["meta"][k] = unquote(v)
            continue
        part, sep, key = line.partition(" ")
        if part not in ("train", "val") or not sep or not key:
            raise ValueError(f"{str(p)!r} line {n}: expected 'train <key>' or 'val <key>', got {line!r}.")
        out[part].append(key)
    if not out["train"]:
        raise ValueError(f"subset list {str(p)!r} has no 'train' entries.")
    return out


def _from_list(dataset: Dataset, keys: list[str], path: Path, expect: dict) -> FewShotSplit:
    listed = read_subset_list(path)
    for k, v in expect.items():
        if v is not None and listed["meta"].get(k) != str(v):
            raise ValueError(
                f"subset list {str(path)!r} was drawn with {k}={listed['meta'].get(k)}, but {k}={v} was asked for: "
                "pass another list_file, or delete this one to draw again."
            )
    index = {k: i for i, k in enumerate(keys)}
    missing = [k for k in listed["train"] + listed["val"] if k not in index]
    if missing:
        raise ValueError(
            f"{len(missing)} key(s) of subset list {str(path)!r} are not in the dataset, e.g. {missing[0]!r}: the list "
            "was drawn from another dataset or split."
        )
    return _make(dataset, index, listed["train"], listed["val"], listed["meta"])


def _make(dataset: Dataset, index: dict, train: list[str], val: list[str], meta: dict) -> FewShotSplit:
    train, val = sorted(train), sorted(val)
    return FewShotSplit(
        train=Subset(dataset, [index[k] for k in train]),
        val=Subset(dataset, [index[k] for k in val]) if val else None,
        train_keys=tuple(train),
        val_keys=tuple(val),
        meta={k: str(v) for k, v in meta.items()},
    )


def _split_and_save(dataset, keys, chosen, g, val_fraction, meta, list_file) -> FewShotSplit:
    n_val = _n_val(len(chosen), val_fraction)
    order = [chosen[i] for i in torch.randperm(len(chosen), generator=g).tolist()]
    train, val = order[: len(order) - n_val], order[len(order) - n_val :]
    meta = {**meta, "dataset": type(dataset).__name__, "frames": len(keys)}
    if list_file is not None:
        write_subset_list(list_file, sorted(train), sorted(val), meta)
    return _make(dataset, {k: i for i, k in enumerate(keys)}, train, val, meta)


def fewshot_subset(
    dataset: Dataset,
    shots: int,
    seed: int,
    *,
    list_file: str | os.PathLike | None = None,
    val_fraction: float = 0.3,
) -> FewShotSplit:
    """Draw ``shots`` labelled frames of a training set; for ``shots > 1`` hold out 30 % of them for model selection.

    The frames are the first ``shots`` of ``torch.randperm`` over the sorted keys with a generator seeded by ``seed``;
    a second permutation of the same generator splits them (``round(0.3 * shots)`` held out: 3 of 10, 30 of 100).
    With ``list_file``, an existing file is read instead of drawing (it must record the same ``shots`` and ``seed``),
    and a missing one is written.

    Args:
        dataset: a training split with ``keys`` (any dataset of :mod:`oasis_modules.data`).
        shots: number of labelled frames (1, 10, 100, ...).
        seed: the draw's seed.
        list_file: where the subset is read from, or written to when it does not exist.
        val_fraction: fraction held out for shots > 1 (at least one frame, at most ``shots - 1``).

    Returns:
        A :class:`FewShotSplit`.

    Raises:
        ValueError: if the dataset is not a training split, ``shots`` exceeds it, or a list file disagrees.

    Examples:
        >>> class Toy(torch.utils.data.Dataset):
        ...     keys = [f"frame_{i:03d}" for i in range(50)]
        ...     def __len__(self): return len(self.keys)
        ...     def __getitem__(self, i): return self.keys[i]
        >>> split = fewshot_subset(Toy(), shots=10, seed=1)
        >>> len(split.train), len(split.val), split.train_keys == fewshot_subset(Toy(), 10, seed=1).train_keys
        (7, 3, True)

    """
    keys = _keys_of(dataset)
    if isinstance(shots, bool) or not isinstance(shots, int) or not 1 <= shots <= len(keys):
        raise ValueError(f"shots must be an integer in 1..{len(keys)} (the dataset's size), got {shots!r}.")
    seed = _check_seed(seed)
    expect = {"kind": "fewshot", "shots": shots, "seed": seed}
    if list_file is not None and Path(list_file).is_file():
        return _from_list(dataset, keys, Path(list_file), expect)
    g = torch.Generator().manual_seed(seed)
    ordered = sorted(keys)
    chosen = [ordered[i] for i in torch.randperm(len(ordered), generator=g)[:shots].tolist()]
    return _split_and_save(dataset, keys, chosen, g, val_fraction, expect, list_file)


def one_sequence_subset(
    dataset: Dataset,
    sequence: str | None = None,
    seed: int = 0,
    *,
    list_file: str | os.PathLike | None = None,
    val_fraction: float = 0.3,
) -> FewShotSplit:
    """All the frames of one sequence (a KITTI drive, an NYU scene), 30 % of them held out for model selection.

    Args:
        dataset: a training split with ``keys`` and ``sequences``.
        sequence: the sequence's name; ``None`` draws one (uniformly among the sorted names, by ``seed``).
        seed: seed of the draw and of the held-out frames.
        list_file: where the subset is read from, or written to when it does not exist.
        val_fraction: fraction held out (at least one frame when the sequence has two or more).

    Returns:
        A :class:`FewShotSplit` whose ``meta["sequence"]`` names the sequence.

    Raises:
        ValueError: if the dataset is not a training split or has no sequence of that name, or a list file disagrees.

    Examples:
        >>> class Toy(torch.utils.data.Dataset):
        ...     keys = [f"drive_{i % 3}/{i:04d}" for i in range(30)]
        ...     sequences = [k.split("/")[0] for k in keys]
        ...     def __len__(self): return len(self.keys)
        ...     def __getitem__(self, i): return self.keys[i]
        >>> split = one_sequence_subset(Toy(), "drive_1")
        >>> len(split.train), len(split.val), {k.split("/")[0] for k in split.train_keys}
        (7, 3, {'drive_1'})

    """
    keys = _keys_of(dataset)
    sequences = getattr(dataset, "sequences", None)
    if not isinstance(sequences, Sequence) or len(sequences) != len(keys):
        raise TypeError(f"dataset must have `sequences`, one name per sample; {type(dataset).__name__} has none.")
    seed = _check_seed(seed)
    names = sorted(set(sequences))
    if sequence is not None and sequence not in names:
        shown = ", ".join(repr(n) for n in names[:5]) + (", ..." if len(names) > 5 else "")
        raise ValueError(f"sequence {sequence!r} is not in the dataset ({len(names)} sequences: {shown}).")
    expect = {"kind": "sequence", "sequence": sequence, "seed": seed}
    if list_file is not None and Path(list_file).is_file():
        return _from_list(dataset, keys, Path(list_file), expect)
    g = torch.Generator().manual_seed(seed)
    if sequence is None:
        sequence = names[int(torch.randint(len(names), (1,), generator=g))]
    chosen = sorted(k for k, s in zip(keys, sequences, strict=True) if s == sequence)
    return _split_and_save(dataset, keys, chosen, g, val_fraction, {**expect, "sequence": sequence}, list_file)
