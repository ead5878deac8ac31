"""Loading Depth Anything V2 checkpoints from local files into a frozen model, and rewriting them as safetensors.

The file is read by :func:`~oasis_modules.mde.read_state_dict` (safely: nothing is fetched from a hub, a pickle
with code in it is refused before any of it runs, a file that declares far more data than any Depth Anything V2
checkpoint is refused before it is inflated, and a NaN, inf or bit-flipped weight is refused with its key), the
encoder is detected from the shapes, and every key is checked against the model before the weights are loaded with
``strict=True``.
"""

from __future__ import annotations

import os
import re
import warnings
from pathlib import Path

import torch
from safetensors.torch import save_file

from oasis_modules.mde.depth_anything import DEPTH_ANYTHING_V2_CONFIGS, KINDS, DepthAnythingV2
from oasis_modules.mde.maps_io import atomic_path
from oasis_modules.mde.reading import (
    SAFETENSORS_SUFFIX,
    WIDTH_KEYS,
    CheckpointError,
    Hints,
    check_weight_dtypes,
    file_sha256,
    read_with_hints,
)

__all__ = ["convert_checkpoint", "detect_encoder", "load_depth_anything_v2"]

_BLOCK = re.compile(r"^(?:pretrained\.blocks|backbone\.encoder\.layer)\.(\d+)\.")
_EXAMPLES = 2  # keys shown per group
_GROUPS = 2  # groups of keys shown per kind of mismatch (missing, unexpected, wrong shape)


def detect_encoder(state_dict: dict[str, torch.Tensor]) -> str:
    """The encoder (``"vits"``, ``"vitb"``, ``"vitl"``, ``"vitg"``) a state dict holds, from its token width.

    The four official widths (384, 768, 1024, 1536) differ, so the class token tells the encoder; whether every block
    is there is for the key check of :func:`load_depth_anything_v2`. Both the official and the transformers layout
    are understood.

    Raises:
        CheckpointError: if the state dict has no DINOv2 class token, or one of no official width.

    Examples:
        >>> sd = {"pretrained.cls_token": torch.zeros(1, 1, 384)}
        >>> sd.update({f"pretrained.blocks.{i}.norm1.weight": torch.ones(384) for i in range(12)})
        >>> detect_encoder(sd)
        'vits'

    """
    key = next((k for k in WIDTH_KEYS if k in state_dict), None)
    if key is None:
        some = sorted(state_dict)[:6]
        raise CheckpointError(
            f"the checkpoint does not look like Depth Anything V2: it has no {' or '.join(map(repr, WIDTH_KEYS))} "
            f"(its first keys: {some})."
        )
    width = int(state_dict[key].shape[-1])
    for name, cfg in DEPTH_ANYTHING_V2_CONFIGS.items():
        if cfg.embed_dim == width:  # the width alone tells them apart; missing blocks show in the key check
            return name
    blocks = len({m.group(1) for k in state_dict if (m := _BLOCK.match(k))})
    known = ", ".join(f"{n}: {c.embed_dim} wide" for n, c in DEPTH_ANYTHING_V2_CONFIGS.items())
    raise CheckpointError(f"the checkpoint holds a ViT {width} wide with {blocks} blocks, none of ({known}).")


def _group(key: str) -> str:
    parts = ["*" if p.isdigit() else p for p in key.split(".")]
    return ".".join(parts[:3]) if len(parts) > 3 else (".".join(parts[:-1]) or key)


def _mismatch_report(model: torch.nn.Module, sd: dict[str, torch.Tensor], source: str) -> str | None:
    """A message that groups the missing, unexpected and wrongly shaped keys by prefix; ``None`` if all fit."""
    expected = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    missing = [k for k in expected if k not in sd]
    unexpected = [k for k in sd if k not in expected]
    wrong = [k for k in expected if k in sd and tuple(sd[k].shape) != expected[k]]
    if not (missing or unexpected or wrong):
        return None
    name = f"a Depth Anything V2 {getattr(model, 'encoder', '')} model".replace("  ", " ")
    lines = [
        f"{source} does not fit {name}: {len(missing)} missing, {len(unexpected)} unexpected and "
        f"{len(wrong)} wrongly shaped key(s)."
    ]
    for title, keys in (("missing", missing), ("unexpected", unexpected), ("wrong shape", wrong)):
        if not keys:
            continue
        lines.append(f"  {title} ({len(keys)}):")
        groups: dict[str, list[str]] = {}
        for k in keys:
            groups.setdefault(_group(k), []).append(k)
        for prefix, members in list(groups.items())[:_GROUPS]:
            if title == "wrong shape":
                shown = "; ".join(
                    f"{k} expected {expected[k]}, found {tuple(sd[k].shape)}" for k in members[:_EXAMPLES]
                )
            else:
                shown = "e.g. " + ", ".join(members[:_EXAMPLES])
            lines.append(f"    {prefix}: {len(members)} key(s), {shown};")
        if len(groups) > _GROUPS:
            rest = sum(len(m) for m in list(groups.values())[_GROUPS:])
            lines.append(f"    ... and {rest} more key(s) in {len(groups) - _GROUPS} more group(s)")
    return "\n".join(lines)


def _resolve_kind(path: Path, hints: Hints, kind: str, max_depth: float | None) -> tuple[str, float | None]:
    """Check the asked kind against what the file says; fill in a metric model's range from it."""
    if hints.kind is not None and hints.kind != kind:
        message = f"{str(path)!r} holds a {hints.kind} model (so says {hints.source}), but kind={kind!r} was asked"
        if hints.strong:
            raise CheckpointError(f"{message}; pass kind={hints.kind!r}.")
        warnings.warn(f"{message}; pass kind={hints.kind!r} if the name is right.", UserWarning, stacklevel=3)
    if kind == "metric" and max_depth is None and hints.kind == "metric":
        max_depth = hints.max_depth
        if max_depth is not None and not hints.strong:  # a guess: say it, so that the user can state it
            warnings.warn(
                f"{str(path)!r}: max_depth={max_depth:g} is a guess from {hints.source}; the metric output scales "
                f"with it: pass max_depth={max_depth:g} to state it, or the model's true range.",
                UserWarning,
                stacklevel=3,
            )
    elif kind == "metric" and hints.max_depth is not None and max_depth != hints.max_depth:
        warnings.warn(
            f"max_depth={max_depth} differs from the {hints.max_depth:g} that {hints.source} gives for "
            f"{str(path)!r}; the metric output scales with it.",
            UserWarning,
            stacklevel=3,
        )
    return kind, max_depth


def _check_device_dtype(device: object, dtype: object) -> torch.device:
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise ValueError(f"dtype must be a floating torch.dtype (e.g. torch.float32, torch.bfloat16), got {dtype!r}.")
    try:
        return torch.device(device)  # type: ignore[arg-type]
    except (RuntimeError, TypeError) as err:
        raise ValueError(f"device must name a torch device (e.g. 'cpu', 'cuda:0'), got {device!r}: {err}") from None


def _build_checked(
    path: Path, sd: dict[str, torch.Tensor], encoder: str | None, kind: str, max_depth: float | None
) -> DepthAnythingV2:
    """Build the model on the meta device and check that ``sd`` fits it exactly."""
    detected = detect_encoder(sd)
    if encoder is not None and encoder != detected:
        if encoder not in DEPTH_ANYTHING_V2_CONFIGS:
            raise ValueError(f"encoder must be one of {tuple(DEPTH_ANYTHING_V2_CONFIGS)} or None, got {encoder!r}.")
        cfg = DEPTH_ANYTHING_V2_CONFIGS[detected]
        raise CheckpointError(
            f"encoder={encoder!r} does not match {str(path)!r}: the file holds a {detected!r} model "
            f"({cfg.embed_dim} wide, {cfg.depth} blocks); pass encoder={detected!r}, or encoder=None to detect it."
        )
    with torch.device("meta"):
        model = DepthAnythingV2(detected, kind=kind, max_depth=max_depth)
    report = _mismatch_report(model, sd, repr(str(path)))
    if report is not None:
        raise CheckpointError(report)
    check_weight_dtypes(model.state_dict(), sd, repr(str(path)))
    return model


def load_depth_anything_v2(
    path: str | os.PathLike,
    *,
    encoder: str | None = None,
    kind: str = "relative",
    max_depth: float | None = None,
    device: str | torch.device = "cpu",
    dtype: torch.dtype = torch.float32,
    sha256: str | None = None,
) -> DepthAnythingV2:
    """Load a Depth Anything V2 checkpoint from a local file into a frozen :class:`DepthAnythingV2`.

    Reads the file with :func:`read_state_dict` (safe, unwrapped, transformers layout converted), detects the encoder
    from the shapes, checks that every key is present with its shape (the error groups missing, unexpected and
    wrongly shaped keys by prefix) and loads it with ``strict=True``. The model is built on the meta device first,
    so no random initialisation runs and the weights are not copied twice.

    The kind cannot be read from the weights (relative and metric files have the same keys). When the file says
    what it is (the metadata :func:`convert_checkpoint` writes, or the ``config.json`` beside a transformers file),
    a conflicting ``kind`` is an error; an official metric file name (``..._metric_hypersim_...``,
    ``..._metric_vkitti_...``) only warns. A metric model's ``max_depth`` comes from the same sources when it is
    not given; from the file name (``hypersim`` 20, ``vkitti`` 80) it is a guess, and a warning says so.

    Args:
        path: ``.pth``, ``.pt``, ``.bin``, ``.ckpt`` or ``.safetensors`` file.
        encoder: ``"vits"``, ``"vitb"``, ``"vitl"``, ``"vitg"``, or ``None`` to detect it.
        kind: ``"relative"`` (disparity up to scale and shift) or ``"metric"`` (metres).
        max_depth: range of a metric model (20 indoor, 80 outdoor); read from the file's hints if ``None``.
        device: where the model goes.
        dtype: floating dtype of the parameters (``torch.bfloat16`` halves the memory).
        sha256: optional expected SHA-256 of the file.

    Returns:
        The model, in eval mode, with ``requires_grad=False`` everywhere, on ``device`` in ``dtype``.

    Raises:
        FileNotFoundError: if the file does not exist.
        CheckpointError: if the file is unsafe (a pickle with code: the error names the global it asked for),
            declares more data than any Depth Anything V2 checkpoint, is unreadable, fails the checksum, holds a
            non-finite or implausibly large weight (the error names the first few keys and the count), holds
            another encoder than the one named, does not fit the model, or says it is of another kind.
        ValueError: on a bad ``encoder``, ``kind``, ``max_depth``, ``device`` or ``dtype``.

    Examples:
        >>> import tempfile, pathlib
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "depth_anything_v2_vits.pth"
        >>> torch.save(DepthAnythingV2("vits").state_dict(), path)
        >>> model = load_depth_anything_v2(path)
        >>> model.encoder, model.training, any(p.requires_grad for p in model.parameters())
        ('vits', False, False)

    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}.")
    dev = _check_device_dtype(device, dtype)
    p = Path(path)
    sd, hints = read_with_hints(p, sha256)
    kind, max_depth = _resolve_kind(p, hints, kind, max_depth)
    model = _build_checked(p, sd, encoder, kind, max_depth)
    model.load_state_dict(sd, strict=True, assign=True)
    model = model.to(device=dev, dtype=dtype)
    model.eval()
    model.requires_grad_(False)
    return model


def convert_checkpoint(
    src: str | os.PathLike,
    dst: str | os.PathLike,
    *,
    encoder: str | None = None,
    kind: str | None = None,
    max_depth: float | None = None,
    sha256: str | None = None,
    overwrite: bool = False,
) -> dict[str, str]:
    """Rewrite a checkpoint as a ``.safetensors`` file in the official layout, after checking it fits the model.

    The metadata records the encoder, the kind and range when known (given here, or read from the source's metadata
    or ``config.json``), the source file name and its SHA-256. The file name is only a guess: a kind it suggests is
    not recorded (a warning says so) unless ``kind`` is given; with ``kind="metric"`` and no ``max_depth``, the
    range of an official name is recorded with a warning that it is a guess. :func:`load_depth_anything_v2` reads
    them back. The file is written to a temporary file in the destination folder and moved into place, so an
    interrupted run leaves nothing half-written.

    Args:
        src: the checkpoint to convert (any format :func:`read_state_dict` reads).
        dst: the destination, ending in ``.safetensors``.
        encoder: the expected encoder, or ``None`` to detect it.
        kind: ``"relative"``, ``"metric"`` or ``None`` (from the source's hints, else unrecorded).
        max_depth: range of a metric model (with ``kind="metric"``: from the source's hints if ``None``).
        sha256: optional expected SHA-256 of ``src``.
        overwrite: replace an existing ``dst``.

    Returns:
        The metadata written.

    Raises:
        FileExistsError: if ``dst`` exists and ``overwrite`` is false.
        ValueError: if ``dst`` does not end in ``.safetensors`` or is ``src`` itself.
        CheckpointError: as :func:`load_depth_anything_v2`.

    """
    src_p, dst_p = Path(src), Path(dst)
    if dst_p.suffix.lower() != SAFETENSORS_SUFFIX:
        raise ValueError(f"the destination must end in {SAFETENSORS_SUFFIX}, got {str(dst_p)!r}.")
    if dst_p.exists() and src_p.exists() and dst_p.resolve() == src_p.resolve():
        raise ValueError(f"the destination {str(dst_p)!r} is the source itself.")
    if dst_p.exists() and not overwrite:
        raise FileExistsError(f"{str(dst_p)!r} exists; pass overwrite=True (--overwrite) to replace it.")
    if not dst_p.parent.is_dir():
        raise FileNotFoundError(f"the destination folder {str(dst_p.parent)!r} does not exist.")
    if kind is not None and kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS} or None, got {kind!r}.")
    sd, hints = read_with_hints(src_p, sha256)
    if kind is None and hints.kind is not None and not hints.strong:
        # a guess from the file name is not a fact about the weights: say it, do not record it
        warnings.warn(
            f"{str(src_p)!r}: the name suggests a {hints.kind} model ({hints.source}), but nothing in the file says "
            f"so; the kind is not recorded: pass kind={hints.kind!r} if right.",
            UserWarning,
            stacklevel=2,
        )
    elif kind is None:  # record what the file says of itself (its metadata or config), if anything
        kind = hints.kind
        if kind == "metric" and max_depth is None:
            max_depth = hints.max_depth
    else:
        kind, max_depth = _resolve_kind(src_p, hints, kind, max_depth)
    if kind is None and max_depth is not None:
        raise ValueError(f"max_depth applies to kind='metric' only; pass kind='metric' with max_depth={max_depth!r}.")
    model = _build_checked(src_p, sd, encoder, kind or "relative", max_depth)
    metadata = {"format": "pt", "model": "depth_anything_v2", "encoder": model.encoder, "source": src_p.name}
    metadata["source_sha256"] = file_sha256(src_p)
    if kind is not None:
        metadata["kind"] = kind
    if max_depth is not None:
        metadata["max_depth"] = f"{float(max_depth):.17g}"
    seen: set[int] = set()
    tensors = {}
    for k in model.state_dict():  # the official key order; a tensor sharing memory with another is copied
        t = sd[k].detach().contiguous()
        ptr = t.untyped_storage().data_ptr()
        tensors[k] = t.clone() if ptr in seen else t
        seen.add(ptr)
    with atomic_path(dst_p, overwrite=overwrite) as tmp:
        save_file(tensors, str(tmp), metadata=metadata)
    return metadata
