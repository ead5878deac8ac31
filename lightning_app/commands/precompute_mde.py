"""``oasis-dc precompute-mde``: the Depth Anything V2 maps of a folder of images, offline.

``precompute-mde --weights W --images DIR --out DIR`` writes the monocular map of every image of a folder, one file
per image named after it, with a progress bar. It is resumable: maps already written are skipped, and each map is
written to a temporary file and moved into place, so an interrupted run never leaves a partial map (a temporary
file left by a killed run is removed by a later run once it is an hour old). The settings go to ``mde_manifest.json``
in the output folder; resuming with other settings is refused.

Images are read by the package's one image reader (:func:`oasis_modules.data._io.read_rgb_float`), as the datasets
read them: 8-bit images are scaled by 1/255, 16-bit ones by 1/65535; a float or other pixel type is refused. A file
that cannot be read (empty, corrupt, a float TIFF) or whose map cannot be written is reported and skipped: the other
maps are written, and the command ends with one ``failed: <image>: <reason>`` line per bad file and exit status 1.
A user error before any map is written (a bad option, a missing or unreadable checkpoint, an output that cannot be
written) prints one line and exits with status 2, as every ``oasis-dc`` command.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

from lightning_app.commands._args import (
    MDE_ENCODERS,
    MDE_KINDS,
    CommandParser,
    DefaultsHelpFormatter,
    check_input_file,
    check_output_path,
    fail,
    mde_input_errors,
    one_line,
    torch_device,
)

if TYPE_CHECKING:  # torch and the package are imported where they are used: ``--help`` does not wait for them
    import numpy as np
    import torch

    from oasis_modules.mde import DepthAnythingV2

__all__ = ["IMAGE_SUFFIXES", "list_images", "precompute_mde_main", "read_rgb"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".pgm", ".tif", ".tiff", ".webp")
_FORMATS = {"npy": ".npy", "png": ".png", "pfm": ".pfm"}
_DTYPES = ("bfloat16", "float16", "float32")  # torch dtypes, by name
_MANIFEST_VERSION = 1


def read_rgb(path: str | Path) -> torch.Tensor:
    """Read an image file as a ``(1, 3, H, W)`` float32 RGB tensor in ``[0, 1]``.

    The package's one image reader, :func:`~oasis_modules.data._io.read_rgb_float`: 8-bit values ``/ 255``, 16-bit
    ones ``/ 65535``; grey is repeated over RGB, alpha dropped; the file is decoded as stored (no EXIF rotation), as
    the datasets read it.

    Raises:
        FileNotFoundError: if the file does not exist.
        ValueError: naming the file, if it is empty or undecodable, or not an 8- or 16-bit image of 1, 3 or 4
            channels (a float32 TIFF, say).

    """
    import numpy as np
    import torch

    from oasis_modules.data._io import read_rgb_float

    rgb = read_rgb_float(Path(path))
    return torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).unsqueeze(0)


def list_images(folder: Path, recursive: bool = False) -> list[Path]:
    """The image files of ``folder`` (relative paths, sorted), by suffix; hidden files are skipped.

    Raises:
        FileNotFoundError: if ``folder`` does not exist or is not a folder.
        ValueError: if two images would share a map (``a.png`` and ``a.jpg``).

    """
    from oasis_modules.mde import map_key

    if not folder.is_dir():
        what = "is a file, not a folder" if folder.exists() else "does not exist"
        raise FileNotFoundError(f"image folder {str(folder)!r} {what}.")
    found = (p.relative_to(folder) for p in (folder.rglob("*") if recursive else folder.iterdir()))
    images = sorted(
        rel
        for rel in found
        if rel.suffix.lower() in IMAGE_SUFFIXES
        and not any(s.startswith(".") for s in rel.parts)
        and (folder / rel).is_file()
    )
    owners: dict[str, Path] = {}
    for rel in images:
        key = map_key(rel)
        if key in owners:
            raise ValueError(f"images {str(owners[key])!r} and {str(rel)!r} would both write the map {key!r}.")
        owners[key] = rel
    return images


def _manifest(args: argparse.Namespace, model: DepthAnythingV2, suffix: str) -> dict:
    return {
        "version": _MANIFEST_VERSION,
        "weights": args.weights.name,
        "weights_bytes": args.weights.stat().st_size,
        "encoder": model.encoder,
        "kind": model.kind,
        "max_depth": model.max_depth,
        "space": model.output_space,
        "input_size": model.input_size,
        "dtype": args.dtype,
        "suffix": suffix,
        "png_scale": args.png_scale if suffix == ".png" else None,
    }


def _check_or_write_manifest(out: Path, manifest: dict) -> None:
    from oasis_modules.mde import MANIFEST_NAME, atomic_write

    path = out / MANIFEST_NAME
    if path.is_file():
        try:
            old = json.loads(path.read_text())
        except ValueError as err:
            raise ValueError(f"{str(path)!r} is not valid JSON ({err}); remove it or use another --out.") from None
        diff = [f"{k}: {old.get(k)!r} there, {v!r} now" for k, v in manifest.items() if old.get(k) != v]
        if diff:
            raise ValueError(
                f"{str(out)!r} holds maps made with other settings ({'; '.join(diff)}); use another --out, or "
                "remove the folder to start again."
            )
        return
    text = json.dumps(manifest, indent=2) + "\n"
    atomic_write(path, lambda f: f.write(text.encode()))


def _batches(items: list[tuple[Path, torch.Tensor]], size: int) -> Iterator[list[tuple[Path, torch.Tensor]]]:
    """Consecutive runs of at most ``size`` images of the same size."""
    run: list[tuple[Path, torch.Tensor]] = []
    for item in items:
        if run and (len(run) == size or run[0][1].shape != item[1].shape):
            yield run
            run = []
        run.append(item)
    if run:
        yield run


def _parser() -> CommandParser:
    """The parser of ``oasis-dc precompute-mde``, with every option and its help."""
    parser = CommandParser(
        prog="oasis-dc precompute-mde",
        description="Run Depth Anything V2 on every image of a folder and write one map per image "
        "(OUT/<image name>.<format>), skipping maps already written. Relative models write disparity "
        "(affine-invariant), metric ones depth in metres.",
        formatter_class=DefaultsHelpFormatter,
    )
    parser.add_argument("--weights", type=Path, required=True, help="the checkpoint (.pth/.pt/.safetensors)")
    parser.add_argument("--images", type=Path, required=True, help="the folder of images")
    parser.add_argument("--out", type=Path, required=True, help="the folder of maps (created)")
    parser.add_argument("--encoder", choices=MDE_ENCODERS, help="expected encoder (default: detected from the shapes)")
    parser.add_argument("--kind", choices=MDE_KINDS, default="relative", help="relative (default) or metric")
    parser.add_argument(
        "--max-depth",
        type=float,
        help="range of a metric model in metres, 20 indoor, 80 outdoor (default: the file's metadata or config; an "
        "official file name's range is used with a warning that it is a guess)",
    )
    parser.add_argument("--format", choices=sorted(_FORMATS), default="npy", help="map format (default npy)")
    parser.add_argument(
        "--png-scale",
        type=float,
        help="png only, and then required: stored uint16 = map * scale, e.g. 256 (default: none)",
    )
    parser.add_argument("--input-size", type=int, default=518, help="lower bound of the network sides")
    parser.add_argument("--batch-size", type=int, default=1, help="images per forward pass (same-size runs)")
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda:0")
    parser.add_argument("--dtype", choices=_DTYPES, default="float32", help="parameter dtype")
    parser.add_argument("--recursive", action="store_true", help="also images in subfolders (mirrored in --out)")
    parser.add_argument("--sha256", help="expected SHA-256 of the weights file (default: not checked)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def _check_options(parser: CommandParser, args: argparse.Namespace) -> str:
    """Refuse a batch size or input size out of range, a PNG map without its scale, a device this process lacks."""
    if args.batch_size < 1:
        parser.error(f"--batch-size must be >= 1, got {args.batch_size}")
    if args.input_size < 14:
        parser.error(f"--input-size must be >= 14, got {args.input_size}")
    suffix = _FORMATS[args.format]
    if suffix == ".png" and (args.png_scale is None or not args.png_scale > 0):
        parser.error("--format png needs a positive --png-scale (stored uint16 = map * scale)")
    try:
        torch_device("--device", args.device)  # CUDA on a CPU-only torch, mps, meta: one line, not a traceback
    except ValueError as err:
        parser.error(str(err).rstrip("."))
    return suffix


def _check_paths(args: argparse.Namespace) -> None:
    """Refuse a missing or folder ``--weights``, a file as ``--images``, and an ``--out`` that cannot be written.

    Raises:
        OSError: naming the option and the path (:func:`check_input_file`, :func:`check_output_path`).

    """
    check_input_file("--weights", args.weights, "a checkpoint file (.pth/.pt/.safetensors)")
    if args.images.exists() and not args.images.is_dir():
        raise NotADirectoryError(f"--images: expected a folder of images, got the file {str(args.images)!r}.")
    check_output_path("--out", args.out, "a folder for the maps (created if missing)", folder=True)


def _images(args: argparse.Namespace) -> list[Path]:
    """The images of ``--images`` (:func:`list_images`); a folder without any is an error, not an empty run.

    Raises:
        FileNotFoundError: if ``--images`` is not a folder.
        ValueError: if it holds no image, or two images would share a map.

    """
    images = list_images(args.images, args.recursive)
    if not images:  # "0 map(s) written" with status 0 would pass for a finished run
        deeper = "" if args.recursive else "; --recursive also reads its subfolders"
        raise ValueError(
            f"--images {str(args.images)!r} holds no image ({', '.join(IMAGE_SUFFIXES)}; hidden files are "
            f"skipped){deeper}."
        )
    return images


def _load_model(args: argparse.Namespace) -> DepthAnythingV2:
    """The model of ``--weights`` with the options' encoder, kind, range, device, dtype, checksum and input size."""
    import torch

    from oasis_modules.mde import load_depth_anything_v2

    model = load_depth_anything_v2(
        args.weights,
        encoder=args.encoder,
        kind=args.kind,
        max_depth=args.max_depth,
        device=args.device,
        dtype=getattr(torch, args.dtype),
        sha256=args.sha256,
    )
    model.input_size = args.input_size
    return model


def _prepare_out(args: argparse.Namespace, model: DepthAnythingV2, suffix: str) -> None:
    """Create ``--out`` and write its manifest, or check that the one there has the same settings.

    Raises:
        OSError: naming ``--out`` where the system cannot write it (it would name a folder above it or a hidden
            temporary file).
        ValueError: for a manifest there of other settings, or one that is not JSON.

    """
    try:
        args.out.mkdir(parents=True, exist_ok=True)
        _check_or_write_manifest(args.out, _manifest(args, model, suffix))
    except OSError as err:
        if err.errno is None:
            raise
        raise OSError(f"--out: cannot write the maps in {str(args.out)!r} ({err.strerror or err})") from None


def _read_images(args: argparse.Namespace, chunk: list[Path], failed: list[str]) -> list[tuple[Path, torch.Tensor]]:
    """The images of ``chunk`` that can be read, as ``(name, image)``; each one that cannot goes to ``failed``."""
    loaded = []
    for rel in chunk:
        try:
            loaded.append((rel, read_rgb(args.images / rel)))
        except (ValueError, OSError) as err:
            failed.append(f"{rel}: {one_line(err)}")
    return loaded


def _write_maps(
    targets: dict[Path, Path],
    batch: list[tuple[Path, torch.Tensor]],
    value: np.ndarray,
    png_scale: float | None,
    failed: list[str],
) -> None:
    """Write the map of every image of ``batch``; each one that cannot be written goes to ``failed``."""
    from oasis_modules import mde

    for (rel, _), m in zip(batch, value, strict=True):
        try:
            targets[rel].parent.mkdir(parents=True, exist_ok=True)
            mde.write_map(targets[rel], m[0], png_scale=png_scale, overwrite=False)
        except FileExistsError:  # another run wrote this map meanwhile: it stays, as a resumed run keeps it
            continue
        except (ValueError, OSError) as err:
            failed.append(f"{rel}: {one_line(err)}")


def _run(args: argparse.Namespace, model: DepthAnythingV2, images: list[Path], suffix: str) -> tuple[int, int, list]:
    """Write the maps not written yet, with a progress bar; return ``(written, already there, failed lines)``."""
    import torch
    from tqdm import tqdm

    from oasis_modules.mde import map_key

    targets = {rel: args.out / (map_key(rel) + suffix) for rel in images}
    pending = [rel for rel in images if not targets[rel].is_file()]
    done, failed = len(images) - len(pending), []
    bar = tqdm(total=len(images), initial=done, unit="image", desc="precompute-mde", disable=args.no_progress)
    device, chunk = torch.device(args.device), args.batch_size * 8  # read a few batches' worth at a time
    with bar, torch.no_grad():
        for start in range(0, len(pending), chunk):
            unread = len(failed)
            loaded = _read_images(args, pending[start : start + chunk], failed)
            bar.update(len(failed) - unread)
            for batch in _batches(loaded, args.batch_size):
                x = torch.cat([t for _, t in batch]).to(device)
                value = model.infer(x).value.float().cpu().numpy()
                _write_maps(targets, batch, value, args.png_scale, failed)
                bar.update(len(batch))
    return len(pending) - len(failed), done, failed


def _report(prog: str, out: Path, written: int, done: int, failed: list[str]) -> int:
    """Print the counts and every failed image; return 1 if any failed, else 0."""
    print(f"{written} map(s) written, {done} already there, {len(failed)} failed; in {out}")
    if failed:
        print(f"{prog}: {len(failed)} image(s) failed (the other maps are written):", file=sys.stderr)
    for line in failed:
        print(f"  failed: {line}", file=sys.stderr)
    return 1 if failed else 0


def precompute_mde_main(argv: list[str]) -> int:
    """``oasis-dc precompute-mde``: write the monocular maps of a folder of images, resumably.

    Args:
        argv: the command's arguments, after ``precompute-mde``.

    Returns:
        0 when every map is written (or was there), 1 when some images failed (each is listed; the other maps are
        written), 2 for a user error before any map is written.

    """
    parser = _parser()
    args = parser.parse_args(argv)
    suffix = _check_options(parser, args)
    try:
        _check_paths(args)
    except OSError as err:
        return fail(parser.prog, err)
    try:
        images = _images(args)
        model = _load_model(args)
        _prepare_out(args, model, suffix)
    except mde_input_errors() as err:
        return fail(parser.prog, err)
    written, done, failed = _run(args, model, images, suffix)
    return _report(parser.prog, args.out, written, done, failed)
