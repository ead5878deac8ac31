"""Safe reading of checkpoint files: ``.pth`` / ``.pt`` through ``weights_only`` unpickling, and ``.safetensors``.

Nothing is fetched from a hub. A PyTorch pickle is read only through ``torch.load(..., weights_only=True)``, which
rebuilds tensors and plain containers and refuses any other object, so a file with code in it is rejected before
any of that code runs.

Before a file is parsed, the sizes it declares are checked: a zip checkpoint's central directory (read without
inflating anything), a safetensors header against the size of the file. A file that declares more than
:data:`MAX_CHECKPOINT_BYTES`, or whose compressed entries would inflate to more than :data:`MAX_INFLATED_BYTES`, is
refused. After it is read, every floating-point tensor is checked (one pass, no copy) for NaN, inf and values beyond
:data:`MAX_ABS_WEIGHT`, which bit-flipped data and diverged training runs give and which a trained network never has.
"""

from __future__ import annotations

import _compat_pickle
import hashlib
import json
import math
import os
import pickle
import pickletools
import re
import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file

from oasis_modules.mde.depth_anything import DEPTH_ANYTHING_V2_CONFIGS, KINDS
from oasis_modules.mde.hf_layout import from_transformers_layout, is_transformers_layout

__all__ = [
    "MAX_ABS_WEIGHT",
    "MAX_CHECKPOINT_BYTES",
    "MAX_INFLATED_BYTES",
    "CheckpointError",
    "file_sha256",
    "read_state_dict",
]

MAX_CHECKPOINT_BYTES = 6 << 30
"""The most data a checkpoint may declare: 6 GiB. The largest Depth Anything V2 model, ViT-G (1.26 B parameters), is
about 5.0 GB in float32; ViT-L, the largest released one, 1.34 GB."""

MAX_INFLATED_BYTES = 2 << 30
"""The most the compressed entries of a zip checkpoint may inflate to: 2 GiB. ``torch.save`` stores its entries
uncompressed, so only an archive made by other means has compressed ones; 2 GiB is above the largest released
checkpoint (ViT-L, 1.34 GB); a zip bomb of a few MiB declares more."""

MAX_ABS_WEIGHT = 1e10
"""The largest magnitude a loaded floating-point value may have. Trained weights are of order one; a flipped top
exponent bit multiplies a float32 below 2 by 2**128 (and makes one between 1 and 2 inf or NaN)."""

_TORCH_SUFFIXES = (".pth", ".pt", ".bin", ".ckpt")
SAFETENSORS_SUFFIX = ".safetensors"
_WRAPPERS = ("model", "state_dict", "model_state_dict", "module")
_PREFIXES = ("module.", "model.")  # DDP and Lightning-style wrappers, stripped when every key has one
WIDTH_KEYS = ("pretrained.cls_token", "backbone.embeddings.cls_token")
_NAME_MAX_DEPTH = {"hypersim": 20.0, "vkitti": 80.0}  # the official metric file names carry their dataset
_V1_NAME = re.compile(r"depth_anything_vit[slbg]14")
_SHOWN = 3  # bad tensors named in an error
_ZIP_MAGIC = b"PK\x03\x04"  # how torch.load tells its zip format from the legacy one
_SAFETENSORS_MAX_HEADER = 100_000_000  # the safetensors library's own limit
_SAFETENSORS_ITEMSIZE = {"F64": 8, "I64": 8, "U64": 8, "C64": 8, "F32": 4, "I32": 4, "U32": 4, "F16": 2, "BF16": 2}
_SAFETENSORS_ITEMSIZE.update({"I16": 2, "U16": 2, "I8": 1, "U8": 1, "BOOL": 1, "F8_E4M3": 1, "F8_E5M2": 1})
# torch's messages for a refused global, and the lines of advice in them that are not repeated (to load it unsafely)
_REFUSED_GLOBAL = re.compile(r"GLOBAL (\S+) (?:was not an allowed global|whose module \S+ is blocked)")
_TORCH_ADVICE = re.compile(r"weights.only|trust|Check the documentation|Please file an issue|safe_globals", re.I)
# what a pickle can call to run code: refused by weights_only loading, named as such in the error
_CODE_MODULES = {"os", "sys", "subprocess", "shutil", "socket", "ctypes", "importlib", "runpy", "pty", "code", "pdb"}
_CODE_MODULES |= {"multiprocessing", "pickle", "_pickle", "marshal", "types", "webbrowser", "timeit", "asyncio", "io"}
_CODE_BUILTINS = {"eval", "exec", "compile", "__import__", "getattr", "setattr", "delattr", "open", "breakpoint"}
_CODE_BUILTINS |= {"input", "globals", "vars", "execfile", "apply"}
_STRING_OPS = {"STRING", "BINSTRING", "SHORT_BINSTRING", "UNICODE", "BINUNICODE", "SHORT_BINUNICODE", "BINUNICODE8"}
_NEUTRAL_OPS = {"FRAME", "PROTO", "MEMOIZE", "PUT", "BINPUT", "LONG_BINPUT", "MARK"}


class CheckpointError(ValueError):
    """A checkpoint that is unsafe, unreadable, or does not fit the model asked for."""


@dataclass
class Hints:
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


def _python3_name(module: str, name: str) -> str:
    """The dotted name of a pickled global as Python 3 knows it (protocol 2 writes some under their Python 2 names)."""
    module, name = _compat_pickle.NAME_MAPPING.get(
        (module, name), (_compat_pickle.IMPORT_MAPPING.get(module, module), name)
    )
    return f"{'os' if module in ('posix', 'nt') else module}.{name}"


def _torch_global(text: str) -> str | None:
    """The global that torch's restricted unpickler refused, from its message (``GLOBAL eval`` means a builtin)."""
    match = _REFUSED_GLOBAL.search(text)
    if match is None:
        return None
    module, _, name = match.group(1).rpartition(".")
    return _python3_name(module or "builtins", name)


def _scan_globals(f: Any, found: list[str]) -> None:
    """Add the globals one pickle names to ``found``, from its opcodes alone (nothing is built, nothing is run)."""
    pushed: list[str | None] = []
    memo: dict[int, str | None] = {}
    for op, arg, _ in pickletools.genops(f):
        if op.name == "GLOBAL":
            module, _, name = str(arg).partition(" ")
            found.append(_python3_name(module, name))
        elif op.name == "STACK_GLOBAL" and len(pushed) >= 2 and None not in pushed[-2:]:
            found.append(_python3_name(str(pushed[-2]), str(pushed[-1])))
        elif op.name == "MEMOIZE" or op.name.endswith("PUT"):
            memo[len(memo) if arg is None else arg] = pushed[-1] if pushed else None
        elif op.name in _STRING_OPS:
            pushed.append(arg.decode("latin-1") if isinstance(arg, bytes) else str(arg))
        elif op.name.endswith("GET"):
            pushed.append(memo.get(arg))
        elif op.name not in _NEUTRAL_OPS:
            pushed.append(None)


def _pickled_global(path: Path) -> str | None:
    """The first global a torch file's pickle names that weights-only loading does not build, or ``None``.

    For the files torch's unpickler stops on before it reaches a global (a pickle of protocol 4 or more, whose first
    opcode it does not know): their opcodes are parsed, never executed.
    """
    found: list[str] = []
    try:
        with open(path, "rb") as raw:
            zipped = raw.read(4) == _ZIP_MAGIC
        if zipped:  # the sizes were checked before: data.pkl is no bomb
            with (
                zipfile.ZipFile(path) as archive,
                archive.open(next(n for n in archive.namelist() if n.endswith("data.pkl"))) as f,
            ):
                _scan_globals(f, found)
        else:
            with open(path, "rb") as f:
                for _ in range(4):  # the legacy format is a magic number, a version, system info, then the data
                    _scan_globals(f, found)
    except Exception:  # a diagnosis only: what cannot be parsed is reported as an unreadable file
        pass
    return next((g for g in found if not _built_by_torch(g)), None)


def _built_by_torch(name: str) -> bool:
    """Whether ``torch.load(weights_only=True)`` builds the global ``name`` (tensors, storages, plain containers)."""
    try:
        from torch._weights_only_unpickler import _get_allowed_globals, _get_user_allowed_globals
    except ImportError:  # a torch without these private helpers
        return name.startswith("torch.") or name in ("collections.OrderedDict", "_codecs.encode", "builtins.set")
    return name in _get_allowed_globals() or name in _get_user_allowed_globals()


def _refusal(path: Path, name: str) -> str:
    module, _, attr = name.rpartition(".")
    if module.split(".")[0] in _CODE_MODULES or (module == "builtins" and attr in _CODE_BUILTINS):
        what = f"it is a pickle that wants to call {name}, which can run any code"
    else:
        what = (
            f"it is a pickle that asks for {name}, which is not a tensor or a plain container (building any other "
            "object from a pickle can run code)"
        )
    return (
        f"{str(path)!r} was refused: {what}. Nothing in it was run. Weights are read as tensors and plain containers "
        "only: re-save them where they were made, as torch.save(model.state_dict(), ...) or as .safetensors."
    )


def _torch_detail(text: str) -> str:
    """The reason torch gives for refusing a file, without its advice to load the file unsafely."""
    if "legacy .tar format" in text:
        return "it is in the legacy .tar format of early torch.save releases, which cannot be read safely"
    text = text.split("WeightsUnpickler error:")[-1]
    kept = [s.strip() for s in re.split(r"\n|(?<=\.)\s+", text) if s.strip() and not _TORCH_ADVICE.search(s)]
    return " ".join(kept) or "no reason given"


def safe_torch_load(path: Path) -> Any:
    """``torch.load(path, weights_only=True)`` on the CPU; a refused global or an unreadable file is a
    :class:`CheckpointError` naming the file (and the global).
    """  # noqa: D205
    try:
        with warnings.catch_warnings():  # a pickle of a newer protocol than torch.save's: explained by the error
            warnings.filterwarnings("ignore", message="Detected pickle protocol", category=UserWarning)
            return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        # The restricted unpickler names the global it refused; a file it stops on earlier is parsed for one.
        name = _torch_global(str(err)) or _pickled_global(path)
        if name is not None:
            raise CheckpointError(_refusal(path, name)) from None
        raise CheckpointError(
            f"{str(path)!r} could not be read as a PyTorch checkpoint (not a torch.save file, or corrupt): "
            f"{_torch_detail(str(err))}"
        ) from None
    except (RuntimeError, EOFError, OSError, ValueError, KeyError) as err:
        raise CheckpointError(
            f"{str(path)!r} could not be read as a PyTorch checkpoint: {_torch_detail(str(err))}"
        ) from None


def _load_safetensors(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    try:
        with safe_open(str(path), framework="pt") as f:
            metadata = dict(f.metadata() or {})
        return load_file(str(path), device="cpu"), metadata
    except (SafetensorError, OSError, ValueError) as err:
        raise CheckpointError(f"{str(path)!r} could not be read as safetensors: {err}") from None


def _zip_data_size(path: Path, on_disk: int) -> int:
    """The uncompressed size a zip checkpoint declares, from its central directory (nothing is inflated)."""
    try:
        with zipfile.ZipFile(path) as archive:
            entries = archive.infolist()
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, ValueError) as err:
        raise CheckpointError(
            f"{str(path)!r} is a zip archive (as torch.save writes) that cannot be read: {err}"
        ) from None
    for e in entries:
        if e.compress_type == zipfile.ZIP_STORED and e.file_size != e.compress_size:
            raise CheckpointError(
                f"{str(path)!r} is corrupt: its entry {e.filename!r} declares {e.file_size:,} bytes but stores "
                f"{e.compress_size:,}."
            )
    inflated = sum(e.file_size for e in entries if e.compress_type != zipfile.ZIP_STORED)
    if inflated > MAX_INFLATED_BYTES:
        raise CheckpointError(
            f"{str(path)!r} was refused before it was inflated: its compressed entries would inflate to {inflated:,} "
            f"bytes from {on_disk:,} bytes on disk, more than the {MAX_INFLATED_BYTES:,} allowed (MAX_INFLATED_BYTES). "
            "torch.save does not compress, and the largest released Depth Anything V2 checkpoint (ViT-L) is about "
            "1.34 GB: this is a zip bomb, or no checkpoint."
        )
    return sum(e.file_size for e in entries)


def _safetensors_data_size(path: Path, on_disk: int) -> int:
    """The tensor data a safetensors header declares, checked against the size of the file and each tensor's shape."""
    with open(path, "rb") as f:
        head = f.read(8)
        n = int.from_bytes(head, "little") if len(head) == 8 else -1
        if not 0 <= n <= min(on_disk - 8, _SAFETENSORS_MAX_HEADER):
            raise CheckpointError(
                f"{str(path)!r} could not be read as safetensors: it declares a header of {max(n, 0):,} bytes, but "
                f"the file has {on_disk:,} bytes (a safetensors header is at most {_SAFETENSORS_MAX_HEADER:,})."
            )
        blob = f.read(n)
    try:
        header = json.loads(blob)
    except ValueError as err:
        raise CheckpointError(
            f"{str(path)!r} could not be read as safetensors: its header is not JSON ({err})."
        ) from None
    if not isinstance(header, dict):
        raise CheckpointError(
            f"{str(path)!r} could not be read as safetensors: its header is a {type(header).__name__}."
        )
    end = 0
    for name, info in header.items():
        if name == "__metadata__":
            continue
        try:
            begin, stop = (int(x) for x in info["data_offsets"])
            shape, dtype = [int(d) for d in info["shape"]], str(info["dtype"])
        except (KeyError, TypeError, ValueError):
            raise CheckpointError(f"{str(path)!r} is corrupt: the header entry of {name!r} is malformed.") from None
        needed = math.prod(shape) * _SAFETENSORS_ITEMSIZE.get(dtype, 0)
        if begin < 0 or stop < begin or (dtype in _SAFETENSORS_ITEMSIZE and needed != stop - begin):
            raise CheckpointError(
                f"{str(path)!r} is corrupt: tensor {name!r} of shape {shape} and dtype {dtype} needs {needed:,} bytes, "
                f"but its data_offsets [{begin}, {stop}] give {stop - begin:,}."
            )
        end = max(end, stop)
    held = on_disk - 8 - n
    if end != held:
        raise CheckpointError(
            f"{str(path)!r} declares {end:,} bytes of tensor data after its header, but holds {held:,}: the file is "
            "truncated, or was changed."
        )
    return end


def check_declared_size(path: Path) -> None:
    """Refuse a file that declares far more data than any Depth Anything V2 checkpoint, before it is parsed."""
    on_disk = path.stat().st_size
    if path.suffix.lower() == SAFETENSORS_SUFFIX:
        declared, verb = _safetensors_data_size(path, on_disk), "declares"
    else:
        with open(path, "rb") as f:
            zipped = f.read(4) == _ZIP_MAGIC
        declared, verb = (_zip_data_size(path, on_disk), "declares") if zipped else (on_disk, "holds")
    if declared > MAX_CHECKPOINT_BYTES:
        raise CheckpointError(
            f"{str(path)!r} {verb} {declared:,} bytes of data, more than the {MAX_CHECKPOINT_BYTES:,} bytes allowed "
            "for a checkpoint (MAX_CHECKPOINT_BYTES; the largest Depth Anything V2 model, ViT-G, is about 5.0 GB in "
            "float32): it is no Depth Anything V2 checkpoint."
        )


def _bad_values(t: torch.Tensor) -> str:
    t = t if t.element_size() > 1 else t.float()  # float8 lacks some kernels; wider types keep their own range
    nan = int(torch.isnan(t).sum())
    inf = int(torch.isinf(t).sum())
    big = int((torch.isfinite(t) & (t.abs() > MAX_ABS_WEIGHT)).sum())
    counts = [f"{nan} NaN"] * bool(nan) + [f"{inf} inf"] * bool(inf) + [f"{big} beyond ±{MAX_ABS_WEIGHT:g}"] * bool(big)
    return f"{t.numel()} values: {', '.join(counts)}"


def _dtype_kind(t: torch.Tensor) -> str:
    if t.is_floating_point() or t.is_complex():
        return "floating" if t.is_floating_point() else "complex"
    return "bool" if t.dtype == torch.bool else "integer"


def check_weight_dtypes(expected: dict[str, torch.Tensor], sd: dict[str, torch.Tensor], source: str) -> None:
    """Refuse the tensors of ``sd`` whose kind of dtype is not that of the model's tensor of the same key.

    A floating weight stored as an integer or bool tensor would be cast silently by ``load_state_dict`` (and skipped
    by the finite-value check); another floating type (float16 weights for a float32 model) is a lossless cast and
    passes. Keys absent from either side are left to the key check.

    Args:
        expected: the model's ``state_dict()`` (on any device, the meta device included).
        sd: the state dict read from the file.
        source: how messages name the file.

    Raises:
        CheckpointError: naming the keys, their dtypes in the file and the model's, and the file.

    """
    bad = [k for k, v in expected.items() if k in sd and _dtype_kind(sd[k]) != _dtype_kind(v)]
    if bad:
        shown = "; ".join(f"{k} ({sd[k].dtype} in the file, the model's {expected[k].dtype})" for k in bad[:_SHOWN])
        more = f"; and {len(bad) - _SHOWN} more" if len(bad) > _SHOWN else ""
        raise CheckpointError(
            f"{source} holds {len(bad)} tensor(s) whose dtype does not fit the model's: {shown}{more}. A weight "
            "stored as an integer or bool tensor is no trained weight (a file written by another tool, or corrupt)."
        )


def check_finite_weights(sd: dict[str, torch.Tensor], source: str) -> None:
    """Refuse a state dict with a NaN, an inf or a value beyond :data:`MAX_ABS_WEIGHT` (one pass, no copy)."""
    bad = []
    for k, t in sd.items():
        if not t.is_floating_point() or t.numel() == 0:
            continue
        try:
            lo, hi = torch.aminmax(t)
        except (RuntimeError, NotImplementedError):  # dtypes without aminmax (float8): widened, one at a time
            lo, hi = torch.aminmax(t.float())
        if not -MAX_ABS_WEIGHT <= float(lo) <= float(hi) <= MAX_ABS_WEIGHT:  # false for NaN
            bad.append(k)
    if bad:
        shown = "; ".join(f"{k} ({_bad_values(sd[k])})" for k in bad[:_SHOWN])
        more = f"; and {len(bad) - _SHOWN} more" if len(bad) > _SHOWN else ""
        raise CheckpointError(
            f"{source} is corrupt: {len(bad)} of {len(sd)} tensors hold values that are not finite or beyond "
            f"±{MAX_ABS_WEIGHT:g}, which no trained weight has (bit-flipped data, or a diverged training run; these "
            f"weights give NaN output): {shown}{more}."
        )


def _hf_config_hints(path: Path, sd: dict[str, torch.Tensor]) -> Hints:
    """Read the ``config.json`` that sits beside a transformers-layout file, if there is one."""
    config_path = path.parent / "config.json"
    if not config_path.is_file():
        return Hints()
    try:
        config = json.loads(config_path.read_text())
    except (OSError, ValueError) as err:
        raise CheckpointError(f"{str(config_path)!r} beside the checkpoint is not valid JSON: {err}") from None
    if config.get("model_type", "depth_anything") != "depth_anything":
        model_type = config.get("model_type")
        raise CheckpointError(f"{str(config_path)!r} describes a {model_type!r} model, not Depth Anything.")
    width = next((sd[k].shape[-1] for k in WIDTH_KEYS if k in sd), None)
    cfg = next((c for c in DEPTH_ANYTHING_V2_CONFIGS.values() if c.embed_dim == width), None)
    out_indices = (config.get("backbone_config") or {}).get("out_indices")
    if cfg is not None and out_indices is not None and list(out_indices) != [i + 1 for i in cfg.layers]:
        raise CheckpointError(
            f"{str(config_path)!r} taps the encoder stages {list(out_indices)}, Depth Anything V2 taps "
            f"{[i + 1 for i in cfg.layers]}: this is another model (Depth Anything V1 taps the last four blocks)."
        )
    kind = {"relative": "relative", "metric": "metric"}.get(config.get("depth_estimation_type", "relative"))
    max_depth = config.get("max_depth") if kind == "metric" else None
    return Hints(kind, None if max_depth is None else float(max_depth), "its config.json", strong=True)


def _metadata_hints(metadata: dict[str, str], source: str) -> Hints:
    """The kind and range the safetensors metadata of ``source`` records; a value that cannot be one is refused."""
    kind = metadata.get("kind")
    if kind is None:
        return Hints()
    if kind not in KINDS:
        raise CheckpointError(f"{source}: its metadata records an unknown kind {kind!r}; expected one of {KINDS}.")
    text = metadata.get("max_depth")
    if not text:
        return Hints(kind, None, "its safetensors metadata", strong=True)
    try:
        max_depth = float(text)
    except ValueError:
        max_depth = math.nan
    if not (math.isfinite(max_depth) and max_depth > 0):
        raise CheckpointError(
            f"{source}: its safetensors metadata gives the metric range as {text!r}; expected a finite number of "
            "metres above 0 (rewrite the file with a valid range: oasis-dc convert-weights)."
        )
    return Hints(kind, max_depth, "its safetensors metadata", strong=True)


def _name_hints(path: Path) -> Hints:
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
            return Hints("metric", depth, f"its name ({token!r} models use max_depth={depth:g})")
    if "metric" in name:
        return Hints("metric", None, "its name")
    return Hints()


def read_with_hints(path: str | os.PathLike, sha256: str | None) -> tuple[dict[str, torch.Tensor], Hints]:
    """:func:`read_state_dict`, and the :class:`Hints` the file gives about itself (kind, range)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint {str(p)!r} does not exist (weights are only read from local files).")
    suffix = p.suffix.lower()
    if suffix not in (*_TORCH_SUFFIXES, SAFETENSORS_SUFFIX):
        raise CheckpointError(f"checkpoint {str(p)!r} must end in one of {(*_TORCH_SUFFIXES, SAFETENSORS_SUFFIX)}.")
    check_declared_size(p)
    if sha256 is not None:
        expected = str(sha256).strip().lower()
        if not re.fullmatch(r"[0-9a-f]{64}", expected):
            raise ValueError(f"sha256 must be 64 hexadecimal digits, got {sha256!r}.")
        found = file_sha256(p)
        if found != expected:
            raise CheckpointError(f"{str(p)!r} has sha256 {found}, expected {expected}: the file differs.")
    if suffix == SAFETENSORS_SUFFIX:
        tensors, metadata = _load_safetensors(p)
        sd, hints = _unwrap(tensors, repr(str(p))), _metadata_hints(metadata, repr(str(p)))
    else:
        sd, hints = _unwrap(safe_torch_load(p), repr(str(p))), Hints()
    check_finite_weights(sd, repr(str(p)))
    if is_transformers_layout(sd):
        hints = _hf_config_hints(p, sd) if not hints.strong else hints
        sd = from_transformers_layout(sd)
    if not hints.strong:
        hints = _name_hints(p)
    return sd, hints


def read_state_dict(path: str | os.PathLike, *, sha256: str | None = None) -> dict[str, torch.Tensor]:
    """Read a checkpoint file safely into a state dict in the official ``pretrained.*`` / ``depth_head.*`` layout.

    ``.pth`` / ``.pt`` / ``.bin`` / ``.ckpt`` go through ``torch.load(map_location="cpu", weights_only=True)``,
    ``.safetensors`` through safetensors. Before it is parsed, the sizes the file declares are checked
    (:data:`MAX_CHECKPOINT_BYTES`, :data:`MAX_INFLATED_BYTES`); after, every floating-point tensor is checked to be
    finite and within :data:`MAX_ABS_WEIGHT`. ``{"model": ...}`` and ``{"state_dict": ...}`` wrappers and DDP
    ``module.`` prefixes are removed; a transformers-layout file is converted
    (:func:`~oasis_modules.mde.hf_layout.from_transformers_layout`). The keys are not checked against a model here.

    Args:
        path: the local file.
        sha256: optional expected SHA-256 (hex) of the file, checked before it is parsed.

    Returns:
        ``{name: tensor}`` on the CPU.

    Raises:
        FileNotFoundError: if the file does not exist.
        CheckpointError: on an unsupported suffix, a wrong checksum, a file that declares more data than any Depth
            Anything V2 checkpoint (or inconsistent sizes), a pickle with code (refused, not run; the error names
            the global it asked for), an unreadable file, content that is not a state dict of tensors, or a tensor
            with a NaN, an inf or a value beyond :data:`MAX_ABS_WEIGHT` (the error names the first few).

    """
    return read_with_hints(path, sha256)[0]
