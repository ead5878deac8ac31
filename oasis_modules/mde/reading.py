"""Safe reading of checkpoint files: ``.pth`` / ``.pt`` through ``weights_only`` unpickling, and ``.safetensors``.

Nothing is fetched from a hub. A PyTorch pickle is read only through ``torch.load(..., weights_only=True)``, which
rebuilds tensors and plain containers and refuses any other object, so a file with code in it is rejected before
any of that code runs.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file

from oasis_modules.mde.depth_anything import DEPTH_ANYTHING_V2_CONFIGS, KINDS
from oasis_modules.mde.hf_layout import from_transformers_layout, is_transformers_layout

__all__ = ["CheckpointError", "file_sha256", "read_state_dict"]

_TORCH_SUFFIXES = (".pth", ".pt", ".bin", ".ckpt")
_SAFETENSORS = ".safetensors"
_WRAPPERS = ("model", "state_dict", "model_state_dict", "module")
_PREFIXES = ("module.", "model.")  # DDP and Lightning-style wrappers, stripped when every key has one
_WIDTH_KEYS = ("pretrained.cls_token", "backbone.embeddings.cls_token")
_NAME_MAX_DEPTH = {"hypersim": 20.0, "vkitti": 80.0}  # the official metric file names carry their dataset
_V1_NAME = re.compile(r"depth_anything_vit[slbg]14")
_CODE_SIGNS = re.compile(r"global|reduce|class|function|build|object", re.IGNORECASE)


class CheckpointError(ValueError):
    """A checkpoint that is unsafe, unreadable, or does not fit the model asked for."""


@dataclass
class _Hints:
    """What a file says about itself beyond its tensors: kind and range, and how sure that is."""

    kind: str | None = None
    max_depth: float | None = None
    source: str = ""
    strong: bool = False  # metadata or config.json (errors on conflict) rather than the file name (warnings)


def file_sha256(path: str | os.PathLike, chunk: int = 1 << 22) -> str:
    """The hex SHA-256 of a file, read in chunks.

    Examples:
        >>> import tempfile, pathlib
        >>> f = pathlib.Path(tempfile.mkdtemp()) / "a.txt"
        >>> _ = f.write_bytes(b"abc")
        >>> file_sha256(f)[:16]
        'ba7816bf8f01cfea'

    """
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def _unwrap(obj: Any, source: str) -> dict[str, torch.Tensor]:
    """Find the tensor state dict in a checkpoint object and strip ``module.`` / ``model.`` prefixes."""
    for _ in range(4):
        if not isinstance(obj, dict):
            raise CheckpointError(f"{source} holds a {type(obj).__name__}, not a state dict of tensors.")
        if obj and all(isinstance(v, torch.Tensor) for v in obj.values()):
            break
        inner = next((obj[k] for k in _WRAPPERS if isinstance(obj.get(k), dict)), None)
        if inner is None:
            odd = [str(k) for k, v in obj.items() if not isinstance(v, torch.Tensor)][:8]
            raise CheckpointError(
                f"{source} holds a dict that is not a state dict of tensors (non-tensor entries: {odd}) and has "
                f"no state dict under any of {list(_WRAPPERS)}."
            )
        obj = inner
    else:
        raise CheckpointError(f"{source}: no state dict of tensors found within 4 levels of nesting.")
    sd = {str(k): v for k, v in obj.items()}
    stripped = True
    while stripped:
        stripped = False
        for prefix in _PREFIXES:
            if all(k.startswith(prefix) for k in sd):
                sd = {k[len(prefix) :]: v for k, v in sd.items()}
                stripped = True
    return sd


def _load_torch(path: Path) -> Any:
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        # The restricted unpickler explains itself on its "WeightsUnpickler error:" line; an object it will not
        # build (a global, a reduce call) is what a pickle with code needs, anything else is a broken file.
        text = str(err)
        detail = text.split("WeightsUnpickler error:", 1)[-1].strip().splitlines()[0] if text else ""
        detail = detail.split(" was not an allowed global")[0]
        if not _CODE_SIGNS.search(detail):
            raise CheckpointError(
                f"{str(path)!r} could not be read as a PyTorch checkpoint (not a torch.save file, or corrupt): {detail}"
            ) from None
        raise CheckpointError(
            f"{str(path)!r} was refused: it is a pickle that holds objects other than tensors and plain containers "
            f"({detail}), and such objects can run code when unpickled. Nothing in it was run. Re-save the "
            "weights where they were made, as torch.save(model.state_dict(), ...) or as .safetensors."
        ) from None
    except (RuntimeError, EOFError, OSError, ValueError, KeyError) as err:
        raise CheckpointError(f"{str(path)!r} could not be read as a PyTorch checkpoint: {err}") from None


def _load_safetensors(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    try:
        with safe_open(str(path), framework="pt") as f:
            metadata = dict(f.metadata() or {})
        return load_file(str(path), device="cpu"), metadata
    except (SafetensorError, OSError, ValueError) as err:
        raise CheckpointError(f"{str(path)!r} could not be read as safetensors: {err}") from None


def _hf_config_hints(path: Path, sd: dict[str, torch.Tensor]) -> _Hints:
    """Read the ``config.json`` that sits beside a transformers-layout file, if there is one."""
    config_path = path.parent / "config.json"
    if not config_path.is_file():
        return _Hints()
    try:
        config = json.loads(config_path.read_text())
    except (OSError, ValueError) as err:
        raise CheckpointError(f"{str(config_path)!r} beside the checkpoint is not valid JSON: {err}") from None
    if config.get("model_type", "depth_anything") != "depth_anything":
        model_type = config.get("model_type")
        raise CheckpointError(f"{str(config_path)!r} describes a {model_type!r} model, not Depth Anything.")
    width = next((sd[k].shape[-1] for k in _WIDTH_KEYS if k in sd), None)
    cfg = next((c for c in DEPTH_ANYTHING_V2_CONFIGS.values() if c.embed_dim == width), None)
    out_indices = (config.get("backbone_config") or {}).get("out_indices")
    if cfg is not None and out_indices is not None and list(out_indices) != [i + 1 for i in cfg.layers]:
        raise CheckpointError(
            f"{str(config_path)!r} taps the encoder stages {list(out_indices)}, Depth Anything V2 taps "
            f"{[i + 1 for i in cfg.layers]}: this is another model (Depth Anything V1 taps the last four blocks)."
        )
    kind = {"relative": "relative", "metric": "metric"}.get(config.get("depth_estimation_type", "relative"))
    max_depth = config.get("max_depth") if kind == "metric" else None
    return _Hints(kind, None if max_depth is None else float(max_depth), "its config.json", strong=True)


def _metadata_hints(metadata: dict[str, str]) -> _Hints:
    kind = metadata.get("kind")
    if kind is None:
        return _Hints()
    if kind not in KINDS:
        raise CheckpointError(f"the file's metadata records an unknown kind {kind!r}.")
    max_depth = metadata.get("max_depth")
    return _Hints(kind, float(max_depth) if max_depth else None, "its safetensors metadata", strong=True)


def _name_hints(path: Path) -> _Hints:
    name = path.name.lower()
    if _V1_NAME.search(name):
        warnings.warn(
            f"{path.name!r} is named like a Depth Anything V1 checkpoint; V1 has the same keys but taps other "
            "encoder blocks, so its outputs would be wrong in this V2 model.",
            UserWarning,
            stacklevel=4,
        )
    for token, depth in _NAME_MAX_DEPTH.items():
        if token in name:
            return _Hints("metric", depth, f"its name ({token!r} models use max_depth={depth:g})")
    if "metric" in name:
        return _Hints("metric", None, "its name")
    return _Hints()


def _read(path: str | os.PathLike, sha256: str | None) -> tuple[dict[str, torch.Tensor], _Hints]:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint {str(p)!r} does not exist (weights are only read from local files).")
    suffix = p.suffix.lower()
    if suffix not in (*_TORCH_SUFFIXES, _SAFETENSORS):
        raise CheckpointError(f"checkpoint {str(p)!r} must end in one of {(*_TORCH_SUFFIXES, _SAFETENSORS)}.")
    if sha256 is not None:
        expected = str(sha256).strip().lower()
        if not re.fullmatch(r"[0-9a-f]{64}", expected):
            raise ValueError(f"sha256 must be 64 hexadecimal digits, got {sha256!r}.")
        found = file_sha256(p)
        if found != expected:
            raise CheckpointError(f"{str(p)!r} has sha256 {found}, expected {expected}: the file differs.")
    if suffix == _SAFETENSORS:
        tensors, metadata = _load_safetensors(p)
        sd, hints = _unwrap(tensors, repr(str(p))), _metadata_hints(metadata)
    else:
        sd, hints = _unwrap(_load_torch(p), repr(str(p))), _Hints()
    if is_transformers_layout(sd):
        hints = _hf_config_hints(p, sd) if not hints.strong else hints
        sd = from_transformers_layout(sd)
    if not hints.strong:
        hints = _name_hints(p)
    return sd, hints


def read_state_dict(path: str | os.PathLike, *, sha256: str | None = None) -> dict[str, torch.Tensor]:
    """Read a checkpoint file safely into a state dict in the official ``pretrained.*`` / ``depth_head.*`` layout.

    ``.pth`` / ``.pt`` / ``.bin`` / ``.ckpt`` go through ``torch.load(map_location="cpu", weights_only=True)``,
    ``.safetensors`` through safetensors. ``{"model": ...}`` and ``{"state_dict": ...}`` wrappers and DDP
    ``module.`` prefixes are removed; a transformers-layout file is converted
    (:func:`~oasis_modules.mde.hf_layout.from_transformers_layout`). The keys are not checked against a model here.

    Args:
        path: the local file.
        sha256: optional expected SHA-256 (hex) of the file, checked before it is parsed.

    Returns:
        ``{name: tensor}`` on the CPU.

    Raises:
        FileNotFoundError: if the file does not exist.
        CheckpointError: on an unsupported suffix, a wrong checksum, a pickle with code (refused, not run), an
            unreadable file, or content that is not a state dict of tensors.

    """
    return _read(path, sha256)[0]
