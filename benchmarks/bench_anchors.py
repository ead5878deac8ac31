"""Occlusion-aware anchors on the real samples: what dropping the see-through LiDAR points changes, and what it costs.

:func:`oasis_modules.anchors.trusted_anchors` drops the points a LiDAR behind the camera sees past a foreground
edge (``docs/anchors.md``; the measurements: ``docs/results/anchors.md``). Filtering here means setting the dropped
points of ``sparse`` to 0 before a method runs.
On the real samples of ``../shared/data`` only (``benchmarks/real_samples.py``):

* **KITTI-DC** frames 5 and 82, in the 1216x352 bottom crop and the full 1242x375 frame (real LiDAR, real semi-dense
  ground truth, the leak-free surrogate map of the task): the Poisson prior, the Laplace fill and the nearest fill
  with (a) all points, (b) the filter with its defaults (no calibration), (c) the filter with the calibration (K,
  KITTI's LiDAR offset), (b') and (c') the same with the image cue (``image=``, the frame's colour image), (d) the
  first rule (5x5 window, one vote; with K) and (e) the oracle filter (every point with a ground truth more than 1 m
  nearer than it), (f) a diagnostic: the defaults' filter with the dropped points
  that the ground truth says were right put back (what those lost points cost), with the morphological fill
  (IP-Basic style) on all points as the reference. Besides the errors: how many points were dropped, the share of
  them with a ground truth value, the share of those the ground truth says were right (within 0.5 m) and how many of
  the oracle's bad points the filter caught.
* **Exact samples**, where every point is right: KITTI object (LiDAR hold-out), NYUv2 and DIODE at 500 points (the tasks
  as given) and at 4 % of the pixels: what the filter's defaults cost, without and with the image cue; for NYUv2 / DIODE
  also the drop count with ``lidar_offset=None`` (a sensor at the camera centre, the right setting there: nothing is
  dropped); for KITTI object also the errors over the held-out returns that the filter, run on the whole scan, trusts.
* **The rules tried** (``RULES``: window, ``min_parallax``, ``min_votes``, a one-sided rule that counts only the nearer
  points on the side the geometry allows, ``_one_sided``, and a majority rule that keeps a point whose own surface has
  as many returns around it as the nearer one, ``_support``, three rules with the pixels' colour and no background
  reference, ``_colour``, and the library's image cue with each of its two constants changed, ``IMAGE_VARIANTS``) on the
  KITTI-DC crop, NYUv2 and DIODE at 4 % and KITTI object; where the filtered Laplace fill's MAE gap to the morphological
  fill lies (edges or smooth surfaces; with the image cue); one timing line (median of 5, one thread; without and with
  the image cue).

The errors are deterministic (no timing noise): RMSE and MAE in mm over the pixels with a ground truth, per frame.

Run: ``OMP_NUM_THREADS=1 python benchmarks/bench_anchors.py [--json PATH]`` (about 4 minutes on an idle core).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import sys
import time

import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from real_samples import SHARED, _t, real_tasks  # noqa: E402

from lightning_app.writer import atomic_write  # noqa: E402
from oasis_modules import PoissonPrior  # noqa: E402
from oasis_modules.anchors import KITTI_LIDAR_OFFSET, trusted_anchors  # noqa: E402
from oasis_modules.baselines import laplace_fill, morphological_fill, nearest_fill  # noqa: E402
from oasis_modules.data._io import read_depth_png, read_rgb  # noqa: E402
from oasis_modules.synthetic import surrogate_relative_map, uniform_samples  # noqa: E402

F_KITTI = 721.5377
K_CROP = torch.tensor([[F_KITTI, 0.0, 596.5593], [0.0, F_KITTI, 149.854], [0.0, 0.0, 1.0]])
K_FULL = torch.tensor([[F_KITTI, 0.0, 609.5593], [0.0, F_KITTI, 172.854], [0.0, 0.0, 1.0]])
RULES = (  # window, min_parallax, min_votes, variant: the defaults first, then the first rule, then the others tried
    ((5, 7), 1.0, 2, None),
    (5, 1.0, 1, None),
    (5, 1.0, 1, "one-sided"),
    (5, 1.0, 2, None),
    ((5, 7), 1.0, 1, None),
    ((5, 9), 1.0, 2, None),
    ((5, 9), 1.0, 3, None),
    ((5, 7), 0.5, 2, None),
    ((5, 7), 2.0, 2, None),
    ((3, 7), 1.0, 2, None),
    ((5, 7), 1.0, 2, "support"),
    ((5, 7), 1.0, 2, "colour < 10"),
    ((5, 7), 1.0, 2, "colour < 20"),
    ((5, 7), 1.0, 2, "colour class"),
    ((5, 7), 1.0, 2, "image"),  # the library's image cue (trusted_anchors(..., image=)), then its two constants
    ((5, 7), 1.0, 2, "image, no box filter"),
    ((5, 7), 1.0, 2, "image, 5x5 box"),
    ((5, 7), 1.0, 2, "image, 1 px beyond"),
    ((5, 7), 1.0, 2, "image, 4 px beyond"),
)
IMAGE_VARIANTS = {
    "image": {},
    "image, no box filter": {"_COLOUR_BLUR": 1},
    "image, 5x5 box": {"_COLOUR_BLUR": 5},
    "image, 1 px beyond": {"_COLOUR_MARGIN": 1.0},
    "image, 4 px beyond": {"_COLOUR_MARGIN": 4.0},
}
"""The image cue with one of its constants changed (``oasis_modules._image_cue._COLOUR_BLUR`` / ``_COLOUR_MARGIN``)."""
PAIR = ("Poisson prior", "Laplace fill")


def _methods(d_max: float, relative: torch.Tensor) -> dict:
    prior = PoissonPrior(space="disparity", d_max=d_max)
    return {"Poisson prior": lambda s: prior(relative, s).clamp(0, d_max), "Laplace fill": laplace_fill,
            "nearest fill": nearest_fill}  # fmt: skip


def _score(pred: torch.Tensor, gt: torch.Tensor) -> tuple[float, float]:
    """RMSE and MAE in mm over the pixels with a ground truth."""
    e = (pred.double() - gt.double())[gt > 0]
    return 1e3 * e.pow(2).mean().sqrt().item(), 1e3 * e.abs().mean().item()


def _geometry(sparse: torch.Tensor, intrinsics: torch.Tensor | None) -> tuple:
    """What the bench-only rules share with ``trusted_anchors`` (KITTI's LiDAR offset).

    Returns ``valid, z, zq, gx, gy, scale, bz``: the valid points, their depth (0 where missing; ``zq``: 1 there), the
    parallax direction ``g = f (b_xy - b_z m_q)`` per pixel, its length, and the offset along the optical axis.
    """
    from oasis_modules.anchors import _camera

    b, _, h, w = sparse.shape
    valid = sparse > 0
    z = torch.where(valid, sparse, torch.zeros_like(sparse)).float()
    bx, by, bz = KITTI_LIDAR_OFFSET
    fx, fy, cx, cy = _camera(intrinsics, b, h, w, z)
    gx = fx * bx - bz * (torch.arange(w, dtype=z.dtype).view(1, 1, 1, w) - cx)
    gy = fy * by - bz * (torch.arange(h, dtype=z.dtype).view(1, 1, h, 1) - cy)
    return valid, z, torch.where(valid, z, torch.ones_like(z)), gx, gy, torch.sqrt(gx * gx + gy * gy), bz


def _one_sided(sparse: torch.Tensor, window: int, min_parallax: float, intrinsics: torch.Tensor | None) -> torch.Tensor:
    """The one-vote rule counting only the nearer points n on the side the geometry allows (a rule tried, not kept).

    A see-through return q lies on the foreground within the band from ``p_q`` towards ``r`` (``r - p_q`` points
    along ``g = f (b_xy - b_z m_q)``), so the foreground reaches ``p_q`` from the other side: n counts only if its
    offset ``d`` from q has ``d . g <= 0``.
    """
    h, w = sparse.shape[-2:]
    valid, z, zq, gx, gy, scale, bz = _geometry(sparse, intrinsics)
    r = window // 2
    padded = torch.nn.functional.pad(z, (r,) * 4)
    drop = torch.zeros_like(valid)
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            zn = padded[..., r + dy : r + dy + h, r + dx : r + dx + w]
            nearer = valid & (zn > 0) & (zn < zq) & (dx * gx + dy * gy <= 0) & ((dx, dy) != (0, 0))
            zn = torch.where(nearer, zn, torch.ones_like(zn))
            drop |= nearer & (scale * (zq - zn) / ((zq - bz) * zn) >= min_parallax)
    return valid & ~drop


def _support(
    sparse: torch.Tensor, window: tuple[int, int], min_parallax: float, min_votes: int, intrinsics: torch.Tensor | None
) -> torch.Tensor:
    """The rule with a majority test (a rule tried, not kept): drop q only if its nearer votes outnumber its support.

    The support of q counts the neighbours on q's own surface: within the parallax band of q both ways (neither
    nearer nor farther by ``min_parallax`` pixels). The idea: a see-through band is a few pixels wide, so the camera
    sees at ``p_q`` the surface most returns around it hit; a correct background point next to an edge keeps the
    returns of its own surface beside it.
    """
    h, w = sparse.shape[-2:]
    valid, z, zq, _, _, scale, bz = _geometry(sparse, intrinsics)
    near_max = scale * zq / (scale + min_parallax * (zq - bz))  # z_n <= near_max: n votes against q
    den = scale - min_parallax * zq  # z_n >= far_min: q would vote against n (none when den <= 0)
    far_min = torch.where(den > 0, zq * (scale - min_parallax * bz) / den.clamp_min(1e-9), torch.full_like(zq, 1e30))
    rows, cols = window
    ry, rx = rows // 2, cols // 2
    padded = torch.nn.functional.pad(torch.where(valid, z, torch.full_like(z, float("inf"))), (rx, rx, ry, ry),
                                     value=float("inf"))  # fmt: skip
    near, same = torch.zeros_like(z), torch.zeros_like(z)
    for dy in range(rows):
        for dx in range(cols):
            if (dy, dx) != (ry, rx):
                zn = padded[..., dy : dy + h, dx : dx + w]
                near += zn <= near_max
                same += (zn > near_max) & (zn < far_min)
    return valid & ~((near >= min_votes) & (near > same))


def _colour(
    sparse: torch.Tensor,
    image: torch.Tensor,
    window: tuple[int, int],
    min_parallax: float,
    min_votes: int,
    intrinsics: torch.Tensor | None,
    variant: str,
) -> torch.Tensor:
    """The defaults' votes with an image cue (rules tried, not kept): the colour of the pixels (CIE Lab).

    ``colour < T``: a nearer neighbour n votes only if its pixel's colour lies within Delta E ``T`` of q's (n and q
    on one surface in the image: a correct background return above an object's top edge differs in colour from the
    object's returns below it). ``colour class``: where the defaults' votes drop q, q is kept if its colour is nearer
    the mean colour of its support (the neighbours within its band, as in ``_support``) than that of its nearer
    votes (the camera sees at q the surface it resembles).
    """
    from kornia.color import rgb_to_lab

    h, w = sparse.shape[-2:]
    valid, z, zq, _, _, scale, bz = _geometry(sparse, intrinsics)
    near_max = scale * zq / (scale + min_parallax * (zq - bz))
    lab = rgb_to_lab(image.float())
    rows, cols = window
    ry, rx = rows // 2, cols // 2
    pz = torch.nn.functional.pad(torch.where(valid, z, torch.full_like(z, float("inf"))), (rx, rx, ry, ry),
                                 value=float("inf"))  # fmt: skip
    pl = torch.nn.functional.pad(lab, (rx, rx, ry, ry), mode="replicate")
    votes, gated, n_count, s_count = (torch.zeros_like(z) for _ in range(4))
    n_sum, s_sum = torch.zeros_like(lab), torch.zeros_like(lab)
    tau = float(variant.split("<")[1]) if "<" in variant else 0.0
    for dy in range(rows):
        for dx in range(cols):
            if (dy, dx) != (ry, rx):
                zn, ln = pz[..., dy : dy + h, dx : dx + w], pl[..., dy : dy + h, dx : dx + w]
                near = zn <= near_max
                same = (zn > near_max) & torch.isfinite(zn)
                votes += near
                gated += near & ((ln - lab).norm(dim=1, keepdim=True) < tau)
                n_sum, n_count = n_sum + near * ln, n_count + near
                s_sum, s_count = s_sum + same * ln, s_count + same
    if "<" in variant:
        return valid & (gated < min_votes)
    d_near = (n_sum / n_count.clamp_min(1) - lab).norm(dim=1, keepdim=True)
    d_same = (s_sum / s_count.clamp_min(1) - lab).norm(dim=1, keepdim=True)
    return valid & ~((votes >= min_votes) & ~((s_count > 0) & (d_same < d_near)))


def _image_rule(t: dict, window, min_parallax: float, min_votes: int, variant: str) -> torch.Tensor:
    """The library's image cue, with the constants of ``IMAGE_VARIANTS[variant]`` set for the call."""
    import contextlib
    from unittest import mock

    import oasis_modules._image_cue as cue

    changed = IMAGE_VARIANTS[variant]
    with mock.patch.multiple(cue, **changed) if changed else contextlib.nullcontext():
        return trusted_anchors(t["sparse"], window=window, min_parallax=min_parallax, min_votes=min_votes,
                               intrinsics=t.get("K"), image=t["image"])  # fmt: skip


def _rule(t: dict, window, min_parallax: float, min_votes: int, variant: str | None) -> torch.Tensor:
    if variant in IMAGE_VARIANTS:
        return _image_rule(t, window, min_parallax, min_votes, variant)
    if variant and variant.startswith("colour"):
        return _colour(t["sparse"], t["image"], window, min_parallax, min_votes, t.get("K"), variant)
    if variant == "one-sided":
        return _one_sided(t["sparse"], window, min_parallax, t.get("K"))
    if variant == "support":
        return _support(t["sparse"], window, min_parallax, min_votes, t.get("K"))
    return trusted_anchors(t["sparse"], window=window, min_parallax=min_parallax, min_votes=min_votes,
                           intrinsics=t.get("K"))  # fmt: skip


def _rule_name(window, min_parallax: float, min_votes: int, variant: str | None) -> str:
    size = f"{window}x{window}" if isinstance(window, int) else f"{window[0]}x{window[1]}"
    return f"{size}, {min_parallax:g} px, {min_votes} vote{'s' if min_votes > 1 else ''}" + (
        f", {variant}" if variant else ""
    )


def _keep(s: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
    return torch.where(keep, s, torch.zeros_like(s))


def _table(head: list[str], rows: list[list], text: int) -> str:
    """A Markdown table: the first ``text`` columns left-aligned, the others right-aligned."""
    rule = ["---"] * text + ["---:"] * (len(head) - text)
    return "\n".join("| " + " | ".join(str(c) for c in r) + " |" for r in [head, rule, *rows])


def _kitti_frames(root: pathlib.Path) -> list[dict]:
    """Frames 5 and 82: the crop of ``real_tasks`` and the full frame (same surrogate recipe and seed)."""
    frames = [dict(t, view="crop", K=K_CROP) for t in real_tasks(root, sets=("kitti_dc",))]
    for i, frame in enumerate(("0000000005", "0000000082")):
        sparse, gt = (
            _t(read_depth_png(root / "kitti_dc" / d / f"{frame}.png", 256.0)) for d in ("velodyne_raw", "groundtruth")
        )
        image = _t(read_rgb(root / "kitti_dc" / "image" / f"{frame}.png"))
        frames.append(dict(name=frame, view="full", K=K_FULL, sparse=sparse, gt=gt, d_max=80.0, seed=i, image=image,
                           relative=surrogate_relative_map(sparse, 1.0, i)))  # fmt: skip
    return frames


def point_rows(frames: list[dict]) -> list[dict]:
    """Per KITTI-DC frame: LiDAR points, those with a ground truth, and those more than 1 m off it, either way."""
    rows = []
    for t in frames:
        s, gt = t["sparse"], t["gt"]
        both = (s > 0) & (gt > 0)
        n, far, near = int(both.sum()), int((both & (s - gt > 1.0)).sum()), int((both & (gt - s > 1.0)).sum())
        rows.append({"view": t["view"], "frame": t["name"], "points": int((s > 0).sum()), "with_gt": n,
                     "farther_1m": far, "nearer_1m": near})  # fmt: skip
    return rows


def kitti_rows(frames: list[dict]) -> list[dict]:
    """Every method x filter on every KITTI-DC frame, with the filter's statistics against the ground truth."""
    rows = []
    for t in frames:
        s, gt = t["sparse"], t["gt"]
        valid, has_gt = s > 0, gt > 0
        bad = valid & has_gt & (s - gt > 1.0)
        image = t["image"]
        masks = {"all": valid, "filter (defaults)": trusted_anchors(s),
                 "filter (calibration)": trusted_anchors(s, intrinsics=t["K"], lidar_offset=KITTI_LIDAR_OFFSET),
                 "filter + image": trusted_anchors(s, image=image),
                 "filter + image (calibration)": trusted_anchors(s, intrinsics=t["K"], image=image),
                 "first rule (5x5, 1 vote)": trusted_anchors(s, window=5, min_votes=1, intrinsics=t["K"]),
                 "oracle (GT > 1 m nearer)": valid & ~bad}  # fmt: skip
        right = valid & ~masks["filter (defaults)"] & has_gt & ((s - gt).abs() < 0.5)
        masks["filter, its GT-right drops restored (diagnostic)"] = masks["filter (defaults)"] | right
        base = {}
        for kind, keep in masks.items():
            drop = valid & ~keep
            stats = {"points": int(valid.sum()), "dropped": int(drop.sum()), "with_gt": int((drop & has_gt).sum()),
                     "right": int((drop & has_gt & ((s - gt).abs() < 0.5)).sum()), "caught": int((drop & bad).sum()),
                     "bad": int(bad.sum())}  # fmt: skip
            for name, method in _methods(t["d_max"], t["relative"]).items():
                rmse, mae = _score(method(_keep(s, keep)), gt)
                b = base.setdefault(name, (rmse, mae))
                rows.append({"view": t["view"], "frame": t["name"], "method": name, "anchors": kind, "rmse_mm": rmse,
                             "mae_mm": mae, "rmse_ratio": rmse / b[0], "mae_ratio": mae / b[1], **stats})  # fmt: skip
        rmse, mae = _score(morphological_fill(s, d_max=100.0), gt)
        rows.append({"view": t["view"], "frame": t["name"], "method": "morphological fill",
                     "anchors": "all (reference)", "rmse_mm": rmse, "mae_mm": mae})  # fmt: skip
    return rows


def _pct(a: int, b: int) -> str:
    return f"{a} ({100 * a / b:.0f} %)" if b else "0"


def format_kitti(rows: list[dict]) -> str:
    head = ["view", "frame", "method", "anchors", "RMSE [mm]", "MAE [mm]", "RMSE ratio", "MAE ratio", "dropped",
            "with GT", "GT-right (< 0.5 m)", "oracle's bad caught"]  # fmt: skip
    cells = []
    for r in rows:
        c = [r["view"], r["frame"], r["method"], r["anchors"], f"{r['rmse_mm']:.1f}", f"{r['mae_mm']:.1f}"]
        if "dropped" not in r:  # the morphological reference
            c += [""] * 6
        else:
            c += [f"{r['rmse_ratio']:.4f}", f"{r['mae_ratio']:.4f}", r["dropped"]]
            stats = [_pct(r["with_gt"], r["dropped"]), _pct(r["right"], r["with_gt"]), f"{r['caught']} / {r['bad']}"]
            c += [""] * 3 if r["anchors"] == "all" else stats
        cells.append(c)
    return _table(head, cells, 4)


def format_kitti_summary(rows: list[dict]) -> str:
    head = ["view", "method", "anchors", "mean RMSE [mm]", "mean MAE [mm]", "mean RMSE ratio", "mean MAE ratio"]
    cells = []
    for key in dict.fromkeys((r["view"], r["method"], r["anchors"]) for r in rows):
        mine = [r for r in rows if (r["view"], r["method"], r["anchors"]) == key]
        mean = {k: statistics.fmean(r[k] for r in mine) for k in ("rmse_mm", "mae_mm", "rmse_ratio", "mae_ratio")
                if k in mine[0]}  # fmt: skip
        ratios = [f"{mean[k]:.4f}" if k in mean else "" for k in ("rmse_ratio", "mae_ratio")]
        cells.append([*key, f"{mean['rmse_mm']:.1f}", f"{mean['mae_mm']:.1f}", *ratios])
    return _table(head, cells, 3)


def exact_tasks(root: pathlib.Path) -> list[dict]:
    """KITTI object (hold-out, as given); NYUv2 and DIODE at 500 points (as given) and at 4 % of the pixels."""
    tasks = [dict(t, density="hold-out") for t in real_tasks(root, sets=("kitti_object",))]
    for t in real_tasks(root, sets=("nyu_v2", "diode_indoor")):
        tasks.append(dict(t, density="500 points"))
        sparse = uniform_samples(t["gt"], int(0.04 * t["gt"].numel()), seed=t["seed"] + 50)
        tasks.append(dict(t, density="4 %", sparse=sparse, relative=surrogate_relative_map(sparse, 1.0, t["seed"])))
    return tasks


def _pair(t: dict, keep: torch.Tensor) -> dict:
    """The prior and the Laplace fill with all points and with ``keep``: errors in mm and the ratios."""
    out = {}
    for name, method in _methods(t["d_max"], t["relative"]).items():
        if name in PAIR:
            (ra, ma), (rf, mf) = (_score(method(s), t["gt"]) for s in (t["sparse"], _keep(t["sparse"], keep)))
            out[name] = {"rmse_mm": ra, "mae_mm": ma, "rmse_filtered_mm": rf, "mae_filtered_mm": mf,
                         "rmse_ratio": rf / ra, "mae_ratio": mf / ma}  # fmt: skip
    return out


def exact_rows(tasks: list[dict], image: bool = False) -> list[dict]:
    """What the filter's defaults (``image``: with the image cue) cost on the exact samples."""
    rows = []
    for t in tasks:
        s = t["sparse"]
        cue = t["image"] if image else None
        keep = trusted_anchors(s, image=cue)
        centre = None if t["set"].startswith("kitti") else int(((s > 0) & ~trusted_anchors(s, lidar_offset=None)).sum())
        rows.append({"set": t["set"], "density": t["density"], "frame": t["name"], "points": int((s > 0).sum()),
                     "dropped": int(((s > 0) & ~keep).sum()), "dropped_centre": centre, **_pair(t, keep)})  # fmt: skip
        if t["set"].startswith("kitti"):  # the scored returns are LiDAR too: score only those the filter trusts
            scan = torch.where(s > 0, s, t["gt"])  # the whole scan (input and held-out returns are disjoint)
            trusted_gt = torch.where(trusted_anchors(scan, image=cue) & (t["gt"] > 0), t["gt"], torch.zeros_like(s))
            rows[-1]["trusted_scored"] = int((trusted_gt > 0).sum())
            rows[-1]["held_out"] = int((t["gt"] > 0).sum())
            rows[-1]["on_trusted"] = _pair(dict(t, gt=trusted_gt), keep)
    return rows


def format_exact(rows: list[dict]) -> str:
    head = ["set", "density", "frame", "points", "dropped (defaults)", "dropped (`lidar_offset=None`)"]
    head += [f"{m} {k}" for m in ("prior", "Laplace") for k in ("RMSE [mm] all / filtered", "RMSE ratio", "MAE ratio")]
    cells = []
    for r in rows:
        c = [r["set"], r["density"], r["frame"], r["points"], r["dropped"]]
        c.append("n/a (LiDAR)" if r["dropped_centre"] is None else r["dropped_centre"])
        for p in (r[name] for name in PAIR):
            c += [
                f"{p['rmse_mm']:.1f} / {p['rmse_filtered_mm']:.1f}",
                f"{p['rmse_ratio']:.4f}",
                f"{p['mae_ratio']:.4f}",
            ]
        cells.append(c)
    summary = []
    for key in dict.fromkeys((r["set"], r["density"]) for r in rows):
        mine = [r for r in rows if (r["set"], r["density"]) == key]
        for name in PAIR:
            worst = max(mine, key=lambda r, n=name: r[n]["rmse_ratio"])
            means = [f"{statistics.fmean(r[name][k] for r in mine):.4f}" for k in ("rmse_ratio", "mae_ratio")]
            summary.append([*key, name, len(mine), *means, f"{worst[name]['rmse_ratio']:.4f} ({worst['frame']})"])
    head2 = ["set", "density", "method", "frames", "mean RMSE ratio", "mean MAE ratio", "worst RMSE ratio (frame)"]
    kitti = [r for r in rows if "on_trusted" in r]
    head3 = ["frame", "held-out returns", "of them trusted", *(f"{m} RMSE ratio: all / trusted" for m in PAIR)]
    cells3 = [
        [
            r["frame"],
            r["held_out"],
            r["trusted_scored"],
            *(f"{r[m]['rmse_ratio']:.4f} / {r['on_trusted'][m]['rmse_ratio']:.4f}" for m in PAIR),
        ]
        for r in kitti
    ]
    means = [
        f"{statistics.fmean(r[m]['rmse_ratio'] for r in kitti):.4f} / "
        f"{statistics.fmean(r['on_trusted'][m]['rmse_ratio'] for r in kitti):.4f}"
        for m in PAIR
    ]
    cells3.append(["mean", "", "", *means])  # fmt: skip
    return "\n\n".join([_table(head, cells, 3), _table(head2, summary, 3),
                        "KITTI object, scored on all held-out returns / on the held-out returns the filter trusts:",
                        _table(head3, cells3, 1)])  # fmt: skip


def rules_rows(groups: dict[str, list[dict]]) -> list[dict]:
    """Mean ratios (filtered / all points) over each group's frames, for each rule of ``RULES``."""
    rows = []
    for rule in RULES:
        for label, tasks in groups.items():
            per = []
            for t in tasks:
                keep = _rule(t, *rule)
                per.append((int(((t["sparse"] > 0) & ~keep).sum()), _pair(t, keep)))
            row = {"rule": _rule_name(*rule), "tasks": label, "dropped": statistics.fmean(d for d, _ in per)}
            row.update({f"{n}/{k}": statistics.fmean(p[n][k] for _, p in per) for n in PAIR
                        for k in ("rmse_ratio", "mae_ratio")})  # fmt: skip
            rows.append(row)
    return rows


def format_rules(rows: list[dict]) -> str:
    keys = [f"{n}/{k}" for n in PAIR for k in ("rmse_ratio", "mae_ratio")]
    head = ["rule (window, band, votes)", "tasks", "mean dropped", "prior RMSE ratio", "prior MAE ratio",
            "Laplace RMSE ratio", "Laplace MAE ratio"]  # fmt: skip
    cells = [[r["rule"], r["tasks"], f"{r['dropped']:.0f}", *(f"{r[k]:.4f}" for k in keys)] for r in rows]
    return _table(head, cells, 2)


def mae_gap_rows(frames: list[dict]) -> list[dict]:
    """Where the filtered Laplace fill's MAE differs from the morphological fill's: edges (a ground-truth jump over
    1 m within 7x7) or smooth surfaces, and above the top LiDAR return of each column or within the LiDAR band; each
    region's share of the summed absolute error difference, per GT pixel (each split adds up to the frame's gap)."""
    rows = []
    for t in frames:
        s, gt = t["sparse"], t["gt"]
        m = gt > 0
        lap = laplace_fill(_keep(s, trusted_anchors(s, image=t["image"])))
        ipb = morphological_fill(s, d_max=100.0)
        hi = torch.nn.functional.max_pool2d(torch.where(m, gt, torch.zeros_like(gt)), 7, 1, 3)
        lo = -torch.nn.functional.max_pool2d(torch.where(m, -gt, torch.full_like(gt, -1e3)), 7, 1, 3)
        edge = m & (hi - lo > 1.0)
        has = s[0, 0] > 0  # above the top LiDAR return of its column: extrapolated by both fills
        top = torch.where(has.any(0), has.float().argmax(0), torch.tensor(float(s.shape[-2]))).long()
        above = (torch.arange(s.shape[-2]).view(-1, 1) < top.view(1, -1))[None, None]
        regions = (("all", m), ("edges", edge), ("smooth", m & ~edge), ("above the top return", m & above),
                   ("LiDAR band", m & ~above))  # fmt: skip
        for region, mask in regions:
            el, ei = (lap - gt)[mask].abs().double(), (ipb - gt)[mask].abs().double()
            rmse = {"rmse_laplace_mm": 1e3 * el.pow(2).mean().sqrt().item(),
                    "rmse_morph_mm": 1e3 * ei.pow(2).mean().sqrt().item()}  # fmt: skip
            rows.append({"frame": t["name"], "region": region, "share": mask.sum().item() / m.sum().item(),
                         "mae_laplace_mm": 1e3 * el.mean().item(), "mae_morph_mm": 1e3 * ei.mean().item(), **rmse,
                         "diff_per_pixel_mm": 1e3 * (el.sum() - ei.sum()).item() / m.sum().item()})  # fmt: skip
    return rows


def format_mae_gap(rows: list[dict]) -> str:
    head = ["frame", "region", "share of GT pixels", "MAE Laplace + filter [mm]", "MAE morphological [mm]",
            "contribution to the MAE gap [mm]", "RMSE Laplace + filter [mm]", "RMSE morphological [mm]"]  # fmt: skip
    cells = [[r["frame"], r["region"], f"{r['share']:.3f}", f"{r['mae_laplace_mm']:.1f}", f"{r['mae_morph_mm']:.1f}",
              f"{r['diff_per_pixel_mm']:+.1f}", f"{r['rmse_laplace_mm']:.0f}", f"{r['rmse_morph_mm']:.0f}"]
             for r in rows]  # fmt: skip
    return _table(head, cells, 2)


def timing(t: dict, runs: int = 5) -> dict:
    """Medians of ``runs`` interleaved runs (after one warm-up) of the filter (with K) and of the prior, in ms."""
    prior = PoissonPrior(space="disparity", d_max=80.0)
    calls = {"trusted_anchors": lambda: trusted_anchors(t["sparse"], intrinsics=K_CROP),
             "trusted_anchors + image": lambda: trusted_anchors(t["sparse"], intrinsics=K_CROP, image=t["image"]),
             "Poisson prior": lambda: prior(t["relative"], t["sparse"])}  # fmt: skip
    times: dict[str, list[float]] = {k: [] for k in calls}
    for _ in range(runs + 1):
        for k, call in calls.items():
            t0 = time.perf_counter()
            call()
            times[k].append(time.perf_counter() - t0)
    return {k: 1e3 * statistics.median(v[1:]) for k, v in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=pathlib.Path, default=SHARED, help="the shared data folder")
    parser.add_argument("--json", type=pathlib.Path, default=None, help="store the numbers here (JSON)")
    args = parser.parse_args()
    if not (args.root / "kitti_dc" / "velodyne_raw").is_dir():
        sys.exit(f"bench_anchors: {args.root / 'kitti_dc'} absent: no real LiDAR samples to measure (see ../shared).")
    torch.set_num_threads(1)
    print(f"# bench_anchors: torch {torch.__version__}, {torch.get_num_threads()} thread, CPU\n")
    frames = _kitti_frames(args.root)
    head = ["view", "frame", "LiDAR points", "with GT", "> 1 m farther than GT", "> 1 m nearer than GT"]
    points = point_rows(frames)
    cells = [[*list(r.values())[:4], f"{r['farther_1m']} ({100 * r['farther_1m'] / r['with_gt']:.2f} %)",
              r["nearer_1m"]] for r in points]  # fmt: skip
    print("## KITTI-DC: the see-through points\n\n" + _table(head, cells, 2) + "\n")
    kitti = kitti_rows(frames)
    print("## KITTI-DC frames 5 and 82 (crop 1216x352 and full 1242x375), per frame\n\n" + format_kitti(kitti))
    print("\n## KITTI-DC, mean over the two frames (ratios: mean of the per-frame ratios)\n")
    print(format_kitti_summary(kitti))
    tasks = exact_tasks(args.root)
    exact = exact_rows(tasks)
    print("\n## Exact samples (every point right): what the filter's defaults cost\n\n" + format_exact(exact))
    exact_image = exact_rows(tasks, image=True)
    print("\n## Exact samples: what the filter's defaults with the image cue cost\n\n" + format_exact(exact_image))
    crop = [f for f in frames if f["view"] == "crop"]
    groups = {"KITTI-DC crop (K)": crop}
    for name, density in (("nyu_v2", "4 %"), ("diode_indoor", "4 %"), ("kitti_object (hold-out)", "hold-out")):
        groups[f"{name.split(' ')[0]} @ {density}"] = [t for t in tasks if (t["set"], t["density"]) == (name, density)]
    gap = mae_gap_rows(crop)
    print("\n## The MAE gap to the morphological fill (crop, defaults with the image cue): where it lies\n")
    print(format_mae_gap(gap))
    rules = rules_rows(groups)
    print("\n## The rules tried (the defaults first; the first rule second)\n")
    print(format_rules(rules))
    times = timing(frames[0])
    a, i, p = times["trusted_anchors"], times["trusted_anchors + image"], times["Poisson prior"]
    print(f"\ntiming: 352x1216 crop of frame {frames[0]['name']}, one thread, median of 5: trusted_anchors "
          f"{a:.1f} ms, with the image cue {i:.1f} ms, Poisson prior {p:.1f} ms ({a / p:.3f}x, "
          f"{i / p:.3f}x)")  # fmt: skip
    if args.json:
        results = {"torch": torch.__version__, "kitti_dc_points": points,
                   "kitti_dc": kitti, "exact": exact, "exact_image": exact_image, "mae_gap": gap, "rules": rules,
                   "timing_ms": times}  # fmt: skip
        args.json.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(args.json, lambda f: f.write(json.dumps(results, indent=1, sort_keys=True).encode()))
        print(f"(stored in {args.json})")


if __name__ == "__main__":
    main()
