"""Writing depth maps: KITTI-format 16-bit PNGs and colour-mapped previews, atomically.

Every file goes through :func:`oasis_modules.mde.maps_io.atomic_write`: a hidden temporary file
(``.<name>.<8 random>.tmp``) beside the target, synced and renamed into place. A temporary file left by a killed run
is removed by the first write to its folder once it is more than an hour old (``STALE_TEMP_AGE_S``); a younger one,
which a concurrent writer may still be filling, and any file of another name are left alone.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import torch
from lightning.pytorch.callbacks import BasePredictionWriter

from oasis_modules.mde.maps_io import atomic_write

__all__ = [
    "DepthPredictionWriter",
    "colorize_depth",
    "preview_with_ground_truth",
    "write_depth_png",
    "write_png_atomic",
]

KITTI_SCALE = 256.0
_MAX_UINT16 = 65535


def write_png_atomic(path: str | os.PathLike, array: np.ndarray) -> Path:
    """Write ``array`` as a PNG at ``path`` atomically (a temporary file in the same folder, then ``os.replace``).

    A reader never sees a half-written file, and an existing file is only replaced once the new one is complete;
    stale temporary files of a killed run in the folder are cleaned as described in the module's documentation.
    """
    ok, buf = cv2.imencode(".png", array)
    if not ok:
        raise RuntimeError(f"could not encode a PNG for {path} (array of shape {array.shape}, dtype {array.dtype}).")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    return atomic_write(path, lambda f: f.write(buf.tobytes()))


def write_depth_png(path: str | os.PathLike, depth: torch.Tensor | np.ndarray, scale: float = KITTI_SCALE) -> Path:
    """Save metric depth ``(H, W)`` (or ``(1, H, W)``) as a 16-bit PNG, ``value = round(depth * scale)``, 0 = missing.

    The KITTI depth-completion format has ``scale = 256``: depths up to 255.99 m, a resolution of 3.9 mm. Zero and
    negative depths are written as 0 (missing): the format has no negative values, and no completion method here
    returns one (they clamp to ``[0, d_max]``). A NaN or infinite depth is refused instead: written as 0 it would pass
    for a missing pixel, and a map that is all NaN (a checkpoint with NaN weights) for an empty one.

    Raises:
        ValueError: naming ``path``, if ``depth`` holds a NaN or infinite value (the count is in the message; nothing
            is written), or if a depth does not fit in 16 bits at this scale (rather than wrapping around silently).

    """
    d = depth.detach().float().cpu().numpy() if isinstance(depth, torch.Tensor) else np.asarray(depth, np.float32)
    d = np.squeeze(d)
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W) or (1, H, W), got shape {tuple(np.shape(depth))}.")
    bad = int(d.size - np.count_nonzero(np.isfinite(d)))
    if bad:
        raise ValueError(
            f"refusing to write {str(path)!r}: the depth map holds {bad} NaN or infinite value(s) of {d.size} pixels "
            "(non-finite model weights or input?); nothing was written."
        )
    d = np.where(d > 0, d, 0.0)
    if d.max(initial=0.0) * scale > _MAX_UINT16 + 0.5:
        raise ValueError(
            f"{str(path)!r}: depth up to {d.max():.2f} m does not fit a 16-bit PNG at scale {scale} "
            f"(max {_MAX_UINT16 / scale:.2f} m)."
        )
    return write_png_atomic(path, np.round(d * scale).astype(np.uint16))


_MISSING_BGR = (128, 128, 128)
"""The preview colour of a pixel without a value (no depth, no ground truth): a neutral grey, in no colour map."""

_FONT = cv2.FONT_HERSHEY_SIMPLEX


def _font_scale(width: int) -> float:
    return 0.35 if width < 480 else 0.45


def _nice_values(lo: float, hi: float) -> list[float]:
    """The 1-2-5 values strictly inside ``(lo, hi)``, e.g. 2, 5, 10, 20, 50 for ``(1.3, 80)``."""
    if not (lo > 0 and hi > lo):
        return []
    out = []
    for exponent in range(int(np.floor(np.log10(lo))), int(np.ceil(np.log10(hi))) + 1):
        for mantissa in (1, 2, 5):
            v = mantissa * 10.0**exponent
            if lo * 1.02 < v < hi / 1.02:
                out.append(v)
    return out


def _fmt(value: float) -> str:
    return f"{value:.1f}" if value < 9.95 and abs(value - round(value)) > 0.05 else f"{value:.0f}"


def _colorbar_strip(
    width: int,
    colormap: int,
    ticks: list[tuple[float, str]],
    caption: str | list[str],
    *,
    reverse: bool = False,
    missing: str | None = "no value",
) -> np.ndarray:
    """A legend strip ``width`` pixels wide (BGR ``uint8``, dark background) to stack under a colour-mapped image.

    Args:
        width: the strip's width in pixels.
        colormap: the OpenCV colour map of the image.
        ticks: ``(position, label)`` pairs, ``position`` in ``[0, 1]`` from the bar's left end; the first ones win
            where labels would overlap.
        caption: the line under the bar (quantity and unit), or such lines from the longest to the shortest: the
            first that fits is drawn (the last one, cut, if none does).
        reverse: the colour map's top value at the left end (e.g. near depths, red in turbo).
        missing: the label of the grey swatch (:data:`_MISSING_BGR`) at the caption's right, cut before " / " when
            too wide (dropped when even that does not fit); ``None``: no swatch.

    """
    scale = _font_scale(width)
    (_, text_h), _ = cv2.getTextSize("0", _FONT, scale, 1)
    pad, bar_h = 3, max(6, text_h)
    margin = min(8, max(width // 20, 1))
    bar_w = max(width - 2 * margin, 2)
    height = pad + bar_h + 3 + text_h + pad + text_h + 2 * pad
    strip = np.full((height, width, 3), 24, np.uint8)
    levels = np.linspace(255.0, 0.0, bar_w) if reverse else np.linspace(0.0, 255.0, bar_w)
    row = cv2.applyColorMap(np.round(levels).astype(np.uint8)[None, :], colormap)
    strip[pad : pad + bar_h, margin : margin + bar_w] = row
    tick_y = pad + bar_h
    label_y = tick_y + 3 + text_h
    taken: list[tuple[int, int]] = []
    for position, label in ticks:
        x = margin + int(round(float(np.clip(position, 0.0, 1.0)) * (bar_w - 1)))
        (tw, _), _ = cv2.getTextSize(label, _FONT, scale, 1)
        x0 = int(np.clip(x - tw // 2, 0, max(width - tw, 0)))
        if any(x0 < b + 4 and a < x0 + tw + 4 for a, b in taken):
            continue
        taken.append((x0, x0 + tw))
        cv2.line(strip, (x, tick_y), (x, tick_y + 2), (255, 255, 255), 1)
        cv2.putText(strip, label, (x0, label_y), _FONT, scale, (255, 255, 255), 1, cv2.LINE_AA)
    caption_y = label_y + pad + text_h + 1
    right = width
    for label in [] if missing is None else dict.fromkeys([missing, missing.split(" / ")[0]]):
        (mw, _), _ = cv2.getTextSize(label, _FONT, scale, 1)
        x_text = width - mw - 2
        x_swatch = x_text - text_h - 3
        if x_swatch > width // 3:
            cv2.rectangle(
                strip, (x_swatch, caption_y - text_h), (x_swatch + text_h - 1, caption_y - 1), _MISSING_BGR, -1
            )
            cv2.putText(strip, label, (x_text, caption_y), _FONT, scale, (255, 255, 255), 1, cv2.LINE_AA)
            right = x_swatch - 6
            break
    options = [caption] if isinstance(caption, str) else list(caption)
    text = next((t for t in options if cv2.getTextSize(t, _FONT, scale, 1)[0][0] <= right - 2), options[-1])
    cv2.putText(strip, text, (2, caption_y), _FONT, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return strip


def _depth_strip(width: int, near: float, far: float, what: str = "", missing: str = "no value") -> np.ndarray:
    """The legend strip of :func:`colorize_depth`'s colours from ``near`` to ``far`` metres (``what``: whose depth)."""
    lo, span = 1.0 / far, max(1.0 / near - 1.0 / far, 1e-9)
    values = [near, far] + _nice_values(near, far)[::-1] if far > near * 1.001 else [far]
    ticks = [(1.0 - (1.0 / v - lo) / span, _fmt(v)) for v in values]
    span_text = f"{_fmt(near)} to {_fmt(far)}"
    caption = [
        f"depth [m]{what}, {span_text}, colour linear in 1/depth",
        f"depth [m]{what}, {span_text}",
        f"depth [m], {span_text}",
        "depth [m]",
    ]
    return _colorbar_strip(width, cv2.COLORMAP_TURBO, ticks, caption, reverse=True, missing=missing)


def colorize_depth(
    depth: torch.Tensor | np.ndarray,
    d_max: float | None = None,
    *,
    d_min: float | None = None,
    colorbar: bool = True,
) -> np.ndarray:
    """A BGR ``uint8`` preview: inverse depth through the turbo colour map (near is red), with its colour bar.

    The colours run linearly in inverse depth from ``d_min`` (red) to ``d_max`` (dark blue); depths outside are
    clipped to the ends. A pixel without a valid depth (zero, negative or non-finite) is neutral grey
    (:data:`_MISSING_BGR`), a colour the map does not use, so that it is not mistaken for a far or a zero depth.

    Args:
        depth: ``(H, W)`` (or with leading ones) depth in metres, 0 = missing.
        d_max: the far end of the colour range (default: the map's largest valid depth).
        d_min: the near end (default: the map's smallest valid depth); pass the same ``d_min`` and ``d_max`` to
            several maps to colour them alike.
        colorbar: stack a legend strip under the map: the colour bar with ticks in metres from ``d_min`` to
            ``d_max``, the unit, and the grey "no value" swatch. ``False``: the ``(H, W, 3)`` map alone.

    Returns:
        ``(H + legend, W, 3)`` with the colour bar, ``(H, W, 3)`` without.

    """
    d = depth.detach().float().cpu().numpy() if isinstance(depth, torch.Tensor) else np.asarray(depth, np.float32)
    d = np.squeeze(d)
    valid = np.isfinite(d) & (d > 0)
    far = float(d_max) if d_max else (float(d[valid].max()) if valid.any() else 1.0)
    near = float(d_min) if d_min else (float(d[valid].min()) if valid.any() else far / 10)
    near = min(near, far)
    lo, hi = 1.0 / far, 1.0 / near
    inv = np.zeros_like(d)
    inv[valid] = 1.0 / d[valid]
    norm = np.clip((inv - lo) / max(hi - lo, 1e-9), 0, 1)
    color = cv2.applyColorMap((norm * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    color[~valid] = _MISSING_BGR
    if not colorbar:
        return color
    return np.concatenate([color, _depth_strip(color.shape[1], near, far)])


def _title_strip(width: int, text: str) -> np.ndarray:
    """A dark strip ``width`` pixels wide with ``text`` in white (cut with "..." to fit)."""
    scale = _font_scale(width)
    (_, text_h), _ = cv2.getTextSize("0", _FONT, scale, 1)
    strip = np.full((text_h + 8, width, 3), 24, np.uint8)
    while text and cv2.getTextSize(text, _FONT, scale, 1)[0][0] > width - 4:
        text = text[:-4] + "..." if len(text) > 4 else ""
    cv2.putText(strip, text, (2, text_h + 3), _FONT, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return strip


def preview_with_ground_truth(
    depth: torch.Tensor | np.ndarray, gt: torch.Tensor | np.ndarray | None, d_max: float | None = None
) -> np.ndarray:
    """The preview of a prediction: with a ground truth, the two side by side, coloured alike, with the RMSE.

    Without a ground truth (``None``, or no valid pixel in it) this is :func:`colorize_depth` of ``depth``. With
    one: the prediction titled with its RMSE in metres over the ground truth's valid pixels, the ground truth beside
    it (grey where it has no value), one colour range for both (the ground truth's and the prediction's valid
    depths, up to ``d_max`` when given) and one colour bar under both.

    Args:
        depth: ``(H, W)`` (or with leading ones) predicted depth in metres.
        gt: the ground truth of the same size in metres, 0 = none; or ``None``.
        d_max: the far end of the colour range.

    Returns:
        A BGR ``uint8`` image.

    """

    def as_array(x):
        x = x.detach().float().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x, np.float32)
        return np.squeeze(x)

    d = as_array(depth)
    g = None if gt is None else as_array(gt)
    if g is None or g.shape != d.shape or not (np.isfinite(g) & (g > 0)).any():
        return colorize_depth(d, d_max)
    scored = np.isfinite(g) & (g > 0) & np.isfinite(d)
    rmse = float(np.sqrt(np.mean((d[scored] - g[scored]) ** 2))) if scored.any() else float("nan")
    both = np.concatenate([x[np.isfinite(x) & (x > 0)] for x in (d, g)])
    far = float(d_max) if d_max else float(both.max())
    near = min(float(both.min()), far)
    width = d.shape[-1]
    panels = []
    for image, title in (
        (d, f"prediction: RMSE {rmse:.3f} m ({int(scored.sum())} px)"),
        (g, "ground truth (grey: none)"),
    ):
        panels.append(
            np.concatenate([_title_strip(width, title), colorize_depth(image, far, d_min=near, colorbar=False)])
        )
    top = np.concatenate([panels[0], np.full((panels[0].shape[0], 2, 3), 24, np.uint8), panels[1]], axis=1)
    return np.concatenate([top, _depth_strip(top.shape[1], near, far, missing="no value / no ground truth")])


class DepthPredictionWriter(BasePredictionWriter):
    """Write every predicted frame to ``output_dir/<key>.png`` (16-bit, KITTI scale) and a colour preview.

    ``oasis-dc predict`` adds one by default (``--writer.*`` sets its options) unless ``--trainer.callbacks`` holds
    a prediction writer already, and prints :meth:`summary` at the end.

    Args:
        output_dir: the output folder; keys with / make sub-folders. None (the default): predictions/ in the run's
            folder (trainer.default_root_dir), resolved when prediction starts.
        preview: also write <key>_preview.png beside each map: the prediction with its colour bar, and beside it
            the frame's ground truth with the prediction's RMSE when the batch holds one (preview_with_ground_truth).
        d_max: the preview colour range's far end.
        overwrite: replace existing files; otherwise an existing output raises before anything is written.

    Attributes:
        written: every file written, previews included, in order.
        num_maps: the depth maps (previews not counted) of the last prediction run, over all processes.

    """

    def __init__(
        self, output_dir: str | None = None, preview: bool = True, d_max: float | None = None, overwrite: bool = False
    ):
        super().__init__(write_interval="batch")
        self._given_dir = None if output_dir is None else Path(output_dir)
        self.output_dir: Path | None = self._given_dir
        self.preview = preview
        self.d_max = d_max
        self.overwrite = overwrite
        self.written: list[Path] = []
        self.num_maps = 0
        self._maps_here = 0

    def setup(self, trainer, pl_module, stage: str) -> None:
        super().setup(trainer, pl_module, stage)
        if self._given_dir is None:
            self.output_dir = Path(trainer.default_root_dir) / "predictions"

    def on_predict_start(self, trainer, pl_module) -> None:
        self._maps_here = 0

    def on_predict_end(self, trainer, pl_module) -> None:
        if trainer.world_size > 1:  # every process writes its share of the frames: count them all
            count = torch.tensor(self._maps_here, device=pl_module.device, dtype=torch.int64)
            self.num_maps = int(trainer.strategy.reduce(count, reduce_op="sum"))
        else:
            self.num_maps = self._maps_here

    def summary(self) -> str:
        """One line: how many depth maps the last run wrote, and where."""
        what = f"{self.num_maps} depth map(s) (16-bit PNG, value = round(256 x metres))"
        return f"wrote {what}{' and their previews' if self.preview else ''} to {self.output_dir}"

    def _target(self, key: str) -> Path:
        rel = Path(key)
        if rel.is_absolute() or ".." in rel.parts:
            raise ValueError(f"a sample key must be a relative path without '..' to name a file, got {key!r}.")
        return self.output_dir / f"{key}.png"

    def write_on_batch_end(self, trainer, pl_module, prediction, batch_indices, batch, batch_idx, dataloader_idx):
        if self.output_dir is None:  # used outside a Trainer's setup
            raise ValueError("DepthPredictionWriter has no output_dir: pass one, or let a Trainer set it up.")
        keys = prediction.get("key") or [f"{batch_idx:06d}_{i}" for i in range(prediction["depth"].shape[0])]
        for i, key in enumerate(keys):
            target = self._target(str(key))
            if target.exists() and not self.overwrite:
                raise FileExistsError(
                    f"{target} exists; pass overwrite=True to replace it (oasis-dc predict: --writer.overwrite=true), "
                    "or another output_dir (--writer.output_dir)."
                )
            self.written.append(write_depth_png(target, prediction["depth"][i]))
            self._maps_here += 1
            if self.preview:
                png = target.with_name(target.stem + "_preview.png")
                gt = batch.get("gt") if isinstance(batch, dict) else None
                image = preview_with_ground_truth(prediction["depth"][i], None if gt is None else gt[i], self.d_max)
                self.written.append(write_png_atomic(png, image))
