"""Figures of depth maps: colour maps with a labelled colour bar, and a prediction beside its ground truth."""

from __future__ import annotations

import cv2
import numpy as np
import torch

__all__ = ["MISSING_BGR", "colorbar_strip", "colorize_depth", "depth_strip", "preview_with_ground_truth"]

MISSING_BGR = (128, 128, 128)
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


def colorbar_strip(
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
        missing: the label of the grey swatch (:data:`MISSING_BGR`) at the caption's right, cut before " / " when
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
                strip, (x_swatch, caption_y - text_h), (x_swatch + text_h - 1, caption_y - 1), MISSING_BGR, -1
            )
            cv2.putText(strip, label, (x_text, caption_y), _FONT, scale, (255, 255, 255), 1, cv2.LINE_AA)
            right = x_swatch - 6
            break
    options = [caption] if isinstance(caption, str) else list(caption)
    text = next((t for t in options if cv2.getTextSize(t, _FONT, scale, 1)[0][0] <= right - 2), options[-1])
    cv2.putText(strip, text, (2, caption_y), _FONT, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return strip


def depth_strip(width: int, near: float, far: float, what: str = "", missing: str = "no value") -> np.ndarray:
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
    return colorbar_strip(width, cv2.COLORMAP_TURBO, ticks, caption, reverse=True, missing=missing)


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
    (:data:`MISSING_BGR`), a colour the map does not use, so that it is not mistaken for a far or a zero depth.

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
    color[~valid] = MISSING_BGR
    if not colorbar:
        return color
    return np.concatenate([color, depth_strip(color.shape[1], near, far)])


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
    return np.concatenate([top, depth_strip(top.shape[1], near, far, missing="no value / no ground truth")])
