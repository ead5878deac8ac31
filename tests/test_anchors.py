"""Tests of oasis_modules/anchors.py: the see-through test against a numpy transcription, synthetic scenes with known
answers, edge cases, the options of the prior, the alignment, the model, the datasets and the CLI."""

from __future__ import annotations

import math
from pathlib import Path
from unittest import mock

import numpy as np
import pytest
import torch

from oasis_modules import (
    KITTI_LIDAR_OFFSET,
    OASISDC,
    PoissonPrior,
    TrustedAnchors,
    align_scale_shift,
    lidar_offset_from_extrinsics,
    trusted_anchors,
)
from tests._host_reads import HOST_READS, OpNames

F_KITTI = 721.5377
SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def _k(f: float, cx: float, cy: float) -> torch.Tensor:
    return torch.tensor([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])


def _reference(sparse: np.ndarray, K: np.ndarray, b, window, min_parallax: float, min_votes: int) -> np.ndarray:
    """The rule of the docstring, pixel by pixel: drop q if at least ``min_votes`` nearer n in the (rows, columns)
    window each have |p_q - r| >= min_parallax."""
    h, w = sparse.shape
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    valid = np.isfinite(sparse) & (sparse > 0)
    keep = valid.copy()
    ry, rx = (window // 2, window // 2) if isinstance(window, int) else (window[0] // 2, window[1] // 2)
    for y in range(h):
        for x in range(w):
            if not valid[y, x]:
                continue
            zq = float(sparse[y, x])
            mx, my = (x - cx) / fx, (y - cy) / fy
            votes = 0
            for yy in range(max(0, y - ry), min(h, y + ry + 1)):
                for xx in range(max(0, x - rx), min(w, x + rx + 1)):
                    if not valid[yy, xx] or sparse[yy, xx] >= zq:
                        continue
                    zn = float(sparse[yy, xx])
                    k = (zq - zn) / ((zq - b[2]) * zn)
                    px, py = fx * k * (b[0] - b[2] * mx), fy * k * (b[1] - b[2] * my)
                    votes += math.hypot(px, py) >= min_parallax
            keep[y, x] = votes < min_votes
    return keep


def _random_sparse(seed: int, h: int = 14, w: int = 18, density: float = 0.35) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    depth = 3.0 + 40.0 * torch.rand(1, 1, h, w, generator=g)
    keep = torch.rand(1, 1, h, w, generator=g) < density
    return torch.where(keep, depth, torch.zeros_like(depth))


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize(
    ("window", "min_parallax", "min_votes"), [((5, 7), 1.0, 2), (5, 1.0, 1), ((3, 5), 0.5, 3), (7, 2.0, 1)]
)
def test_matches_numpy_transcription(seed, window, min_parallax, min_votes):
    sparse = _random_sparse(seed)
    K = _k(F_KITTI, 8.0, 6.5)
    b = (0.05, -0.1, -0.3)
    got = trusted_anchors(
        sparse, window=window, min_parallax=min_parallax, min_votes=min_votes, lidar_offset=b, intrinsics=K
    )
    want = _reference(sparse[0, 0].double().numpy(), K.double().numpy(), b, window, min_parallax, min_votes)
    assert got.dtype == torch.bool and got.shape == sparse.shape
    np.testing.assert_array_equal(got[0, 0].numpy(), want)
    assert int((sparse > 0).sum() - got.sum()) > 0  # the case is not trivial: something was dropped


def test_wide_window_counts_beyond_255_votes():
    sparse = torch.full((1, 1, 20, 20), 10.0)
    sparse[..., 10, 10] = 40.0  # a 17x17 window: 288 neighbours, 250 of them nearer
    sparse[..., 2, 2:19] = sparse[..., 3, 2:19] = 50.0  # 34 farther
    sparse[..., 4, 2:6] = 50.0  # and 4 more
    K = _k(F_KITTI, 9.5, 9.5)
    for votes, dropped in ((250, True), (251, False), (260, False)):
        keep = trusted_anchors(sparse, window=17, min_votes=votes, intrinsics=K)
        want = _reference(sparse[0, 0].double().numpy(), K.double().numpy(), KITTI_LIDAR_OFFSET, 17, 1.0, votes)
        np.testing.assert_array_equal(keep[0, 0].numpy(), want)
        assert bool(keep[..., 10, 10]) is not dropped


def test_default_geometry_is_a_centred_kitti_camera():
    sparse = _random_sparse(3, 20, 30)
    f = 0.6 * 30
    K = _k(f, 14.5, 9.5)
    np.testing.assert_array_equal(
        trusted_anchors(sparse).numpy(), trusted_anchors(sparse, intrinsics=K, lidar_offset=KITTI_LIDAR_OFFSET).numpy()
    )


def _plate_scene(offset, h=60, w=80, f=F_KITTI, plate=(20, 40, 30, 50), z_plate=10.0, z_wall=30.0):
    """LiDAR rays from ``offset`` at a plate (z_plate, rows/cols ``plate`` in the camera) in front of a wall.

    Returns the projected sparse map (nearest return per pixel) and the camera's true depth.
    """
    cx, cy = (w - 1) / 2, (h - 1) / 2
    b = torch.tensor(offset, dtype=torch.float64)
    r0, r1, c0, c1 = plate
    # the plate in metres at z_plate: the camera sees it on rows r0..r1-1, cols c0..c1-1
    y0, y1 = (r0 - 0.5 - cy) * z_plate / f, (r1 - 0.5 - cy) * z_plate / f
    x0, x1 = (c0 - 0.5 - cx) * z_plate / f, (c1 - 0.5 - cx) * z_plate / f
    # LiDAR directions: a KITTI-like fan, a beam every 3 rows and a return every 1.5 columns (in camera pixels)
    v, u = torch.meshgrid(torch.arange(-5.0, h + 5, 3.0), torch.arange(-5.0, w + 5, 1.5), indexing="ij")
    d = torch.stack([(u - cx) / f, (v - cy) / f, torch.ones_like(u)], -1).double()
    t_plate = (z_plate - b[2]) / d[..., 2]
    hit = b + t_plate[..., None] * d
    on_plate = (hit[..., 0] >= x0) & (hit[..., 0] < x1) & (hit[..., 1] >= y0) & (hit[..., 1] < y1)
    t_wall = (z_wall - b[2]) / d[..., 2]
    pts = torch.where(on_plate[..., None], hit, b + t_wall[..., None] * d).reshape(-1, 3)
    px = torch.round(f * pts[:, 0] / pts[:, 2] + cx).long()
    py = torch.round(f * pts[:, 1] / pts[:, 2] + cy).long()
    inside = (px >= 0) & (px < w) & (py >= 0) & (py < h)
    z = torch.full((h, w), float("inf"), dtype=torch.float64).flatten()
    z.scatter_reduce_(0, py[inside] * w + px[inside], pts[inside, 2], reduce="amin")
    z = torch.where(torch.isinf(z), torch.zeros_like(z), z).view(h, w)
    truth = torch.full((h, w), z_wall, dtype=torch.float64)
    truth[r0:r1, c0:c1] = z_plate
    return z[None, None].float(), truth[None, None].float(), _k(f, cx, cy)


def test_plate_in_front_of_a_wall():
    sparse, truth, K = _plate_scene(KITTI_LIDAR_OFFSET)
    valid = sparse > 0
    see_through = valid & (sparse - truth > 1.0)
    assert int(see_through.sum()) >= 5  # the geometry makes some
    keep = trusted_anchors(sparse, intrinsics=K)
    assert not bool((see_through & keep).any()), "every see-through return must be dropped"
    correct = valid & ((sparse - truth).abs() < 0.1)
    assert bool((correct & keep).sum() >= 0.97 * correct.sum())
    plate = valid & (truth == 10.0) & ~see_through
    assert bool(keep[plate].all()), "a nearer point is never dropped for a farther one"


def test_plate_seen_from_the_camera_centre_drops_nothing():
    sparse, truth, K = _plate_scene((0.0, 0.0, 0.0))
    valid = sparse > 0
    assert not bool((valid & ((sparse - truth).abs() > 0.1)).any())
    assert torch.equal(trusted_anchors(sparse, intrinsics=K, lidar_offset=None), valid)


def test_simulated_street_parallax():
    from oasis_modules.synthetic import simulate_lidar, street_scene

    scene = street_scene(seed=0, height=176, width=608)
    offset = (0.0, -0.08, -0.27)  # the simulator's sensor
    sparse = simulate_lidar(scene, offset=offset, seed=0)
    valid, gt = sparse > 0, scene.depth
    bad = valid & (gt > 0) & (sparse - gt > 1.0)
    keep = trusted_anchors(sparse, intrinsics=scene.intrinsics, lidar_offset=offset)
    assert int((bad & ~keep).sum()) >= 0.5 * int(bad.sum()) > 0
    assert int((valid & ~bad & ~keep).sum()) <= 0.02 * int(valid.sum())
    centred = simulate_lidar(scene, offset=(0.0, 0.0, 0.0), seed=0)
    assert torch.equal(trusted_anchors(centred, lidar_offset=None), centred > 0)
    seen = trusted_anchors(sparse, intrinsics=scene.intrinsics, lidar_offset=offset, image=scene.image)
    assert int((bad & ~seen).sum()) >= 0.5 * int(bad.sum())  # the image cue keeps most see-through drops
    assert int((valid & ~bad & ~seen).sum()) < int((valid & ~bad & ~keep).sum())  # and gives correct points back


def test_plate_in_front_of_a_wall_with_its_image():
    sparse, truth, K = _plate_scene(KITTI_LIDAR_OFFSET)
    image = torch.where(truth == 10.0, 0.9, 0.2).expand(1, 3, *truth.shape[-2:])  # the camera's view: plate white
    valid = sparse > 0
    see_through, correct = valid & (sparse - truth > 1.0), valid & ((sparse - truth).abs() < 0.1)
    keep, seen = trusted_anchors(sparse, intrinsics=K), trusted_anchors(sparse, intrinsics=K, image=image)
    assert not bool((see_through & seen).any()), "every see-through return must still be dropped"
    assert int((correct & seen).sum()) > int((correct & keep).sum()), "correct wall returns above the edge come back"


def test_one_plane_nothing_dropped():
    h, w, f, cy = 120, 200, F_KITTI, 10.0
    v = torch.arange(h, dtype=torch.float32).view(h, 1).expand(h, w)
    ground = f * 1.65 / (v - cy).clamp_min(1.0)  # KITTI's road seen from 1.65 m, every second row sampled
    sparse = torch.zeros(1, 1, h, w)
    sparse[..., 12::2, ::2] = ground[12::2, ::2]
    assert torch.equal(trusted_anchors(sparse, intrinsics=_k(f, 100.0, cy)), sparse > 0)
    flat = torch.zeros(1, 1, h, w)
    flat[..., ::3, ::2] = 7.0
    assert torch.equal(trusted_anchors(flat), flat > 0)


def test_border_single_point_and_missing_values():
    K = _k(F_KITTI, 4.0, 4.0)
    one = torch.zeros(1, 1, 9, 9)
    one[..., 0, 0] = 30.0
    assert torch.equal(trusted_anchors(one, intrinsics=K), one > 0)
    corner = one.clone()
    corner[..., 1, 1] = 10.0
    assert torch.equal(trusted_anchors(corner, intrinsics=K), corner > 0)  # one nearer return is one vote of two
    keep = trusted_anchors(corner, intrinsics=K, min_votes=1)
    assert not bool(keep[..., 0, 0]) and bool(keep[..., 1, 1])
    corner[..., 1, 0] = 11.0  # a second return of the near surface
    keep = trusted_anchors(corner, intrinsics=K)
    assert not bool(keep[..., 0, 0]) and bool(keep[..., 1, 1]) and bool(keep[..., 1, 0])
    corner[..., 8, 8], corner[..., 7, 8], corner[..., 8, 5] = 40.0, 12.0, 12.0  # the opposite corner
    assert not bool(trusted_anchors(corner, intrinsics=K)[..., 8, 8])
    bad = torch.zeros(1, 1, 9, 9)
    bad[..., 4, 4] = 30.0
    bad[..., 4, 5], bad[..., 3, 4], bad[..., 5, 4], bad[..., 4, 3] = float("nan"), float("inf"), -5.0, float("-inf")
    keep = trusted_anchors(bad, intrinsics=K)
    assert keep.sum() == 1 and bool(keep[..., 4, 4]), "NaN / inf / negative are missing, never anchors or occluders"


def test_batch_per_sample_geometry_and_counts():
    a, b = _random_sparse(5, 16, 20, 0.5), _random_sparse(6, 16, 20, 0.1)
    Ks = torch.stack([_k(700.0, 9.5, 7.5), _k(300.0, 8.0, 6.0)])
    offs = torch.tensor([[0.06, -0.08, -0.27], [0.0, -0.2, 0.1]])
    both = trusted_anchors(torch.cat([a, b]), intrinsics=Ks, lidar_offset=offs)
    one = [trusted_anchors(x, intrinsics=k, lidar_offset=o) for x, k, o in zip((a, b), Ks, offs, strict=True)]
    assert torch.equal(both, torch.cat(one))
    assert both[0].sum() != both[1].sum()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.float16])
def test_dtypes_and_non_contiguous(dtype):
    sparse = _random_sparse(7, 14, 18)
    want = trusted_anchors(sparse)
    got = trusted_anchors(sparse.to(dtype))
    if dtype == torch.float16:  # rounding of the depths can move a pair across the threshold
        assert (got != want).float().mean() < 0.02
    else:
        assert torch.equal(got, want)
    wide = torch.zeros(1, 1, 14, 36)
    wide[..., ::2] = sparse
    assert torch.equal(trusted_anchors(wide[..., ::2]), trusted_anchors(wide[..., ::2].contiguous()))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
def test_cuda_matches_cpu():
    sparse = _random_sparse(8, 30, 40)
    assert torch.equal(trusted_anchors(sparse.cuda()).cpu(), trusted_anchors(sparse))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
def test_image_cue_cuda_matches_cpu():
    sparse = _random_sparse(8, 30, 40)
    image = torch.nn.functional.interpolate(torch.rand(1, 3, 6, 8), size=(30, 40), mode="bilinear")
    want = trusted_anchors(sparse, image=image)
    for cue in (image.cuda(), image):  # a CPU image is copied over
        got = trusted_anchors(sparse.cuda(), image=cue).cpu()
        assert int((got != want).sum()) <= 1  # the Lab arithmetic may round a near-tie the other way


def test_no_host_reads_and_no_gradient():
    sparse = _random_sparse(9).requires_grad_()
    with OpNames() as names:
        keep = trusted_anchors(sparse, intrinsics=_k(700.0, 8.0, 6.0))
    assert not names.ops & HOST_READS
    assert not keep.requires_grad


def test_errors_name_the_argument():
    s = _random_sparse(0)
    with pytest.raises(
        ValueError, match=r"window must be an odd integer >= 3 or a \(rows, columns\) pair of them, got 4"
    ):
        trusted_anchors(s, window=4)
    with pytest.raises(ValueError, match="window must be an odd integer >= 3 .*, got 1"):
        trusted_anchors(s, window=1)
    with pytest.raises(ValueError, match=r"window must be .*, got \(5, 6\)"):
        trusted_anchors(s, window=(5, 6))
    with pytest.raises(ValueError, match=r"window must be .*, got \(5, 5, 5\)"):
        trusted_anchors(s, window=(5, 5, 5))
    with pytest.raises(ValueError, match=r"min_votes must be an integer in \[1, 34\] for a 5x7 window, got 0"):
        trusted_anchors(s, min_votes=0)
    with pytest.raises(ValueError, match=r"min_votes must be an integer in \[1, 8\] for a 3x3 window, got 9"):
        trusted_anchors(s, window=3, min_votes=9)
    with pytest.raises(ValueError, match="min_votes must be an integer .*, got 1.5"):
        trusted_anchors(s, min_votes=1.5)
    with pytest.raises(ValueError, match="min_parallax"):
        trusted_anchors(s, min_parallax=0.0)
    with pytest.raises(ValueError, match=r"lidar_offset must have shape \(3,\) or \(1, 3\), got \(2,\)"):
        trusted_anchors(s, lidar_offset=(0.0, 1.0))
    with pytest.raises(TypeError, match="lidar_offset must be None, 3 numbers"):
        trusted_anchors(s, lidar_offset="kitti")
    with pytest.raises(ValueError, match=r"intrinsics must have shape \(3, 3\) or \(1, 3, 3\), got \(2, 3\)"):
        trusted_anchors(s, intrinsics=torch.zeros(2, 3))
    with pytest.raises(ValueError, match="sparse"):
        trusted_anchors(torch.zeros(1, 2, 5, 5))
    with pytest.raises(ValueError, match=r"lidar_to_camera must have shape"):
        lidar_offset_from_extrinsics(torch.eye(3))


def test_module_repr_and_extrinsics():
    T = torch.eye(4)
    T[:3, 3] = torch.tensor([0.058, -0.076, -0.272])
    off = lidar_offset_from_extrinsics(T)
    module = TrustedAnchors(lidar_offset=off.tolist())
    assert "window=(5, 7)" in repr(module) and "min_parallax=1" in repr(module) and "min_votes=2" in repr(module)
    s = _random_sparse(1)
    assert torch.equal(module(s), trusted_anchors(s, lidar_offset=off))
    with pytest.raises(ValueError, match="window"):
        TrustedAnchors(window=6)
    with pytest.raises(ValueError, match="min_votes"):
        TrustedAnchors(min_votes=0)
    assert torch.equal(TrustedAnchors(window=3, min_votes=1)(s), trusted_anchors(s, window=3, min_votes=1))


K_SCENE = _k(F_KITTI, 15.5, 11.5)


def _scene(seed=0, h=24, w=32):
    g = torch.Generator().manual_seed(seed)
    depth = 5.0 + 20.0 * torch.rand(1, 1, h, w, generator=g)
    depth[..., 8:16, 10:20] = 4.0
    sparse = torch.zeros_like(depth)
    sparse[..., ::2, ::2] = depth[..., ::2, ::2]
    sparse[..., 9, 11] = 40.0  # a see-through return on the near box
    return depth, sparse


def test_prior_alignment_and_model_options():
    depth, sparse = _scene()
    relative = 1.0 / depth
    f = TrustedAnchors(intrinsics=K_SCENE)
    keep = f(sparse)
    assert not bool(keep[..., 9, 11])
    filtered = torch.where(keep, sparse, torch.zeros_like(sparse))
    torch.testing.assert_close(PoissonPrior(d_max=80.0, anchor_filter=f)(relative, sparse),
                               PoissonPrior(d_max=80.0)(relative, filtered))  # fmt: skip
    got = align_scale_shift(relative, sparse, anchor_filter=f)[0]
    torch.testing.assert_close(got, align_scale_shift(relative, filtered)[0])
    mask = sparse > 10.0
    got = align_scale_shift(relative, sparse, mask, anchor_filter=f)[0]
    torch.testing.assert_close(got, align_scale_shift(relative, sparse, mask & keep)[0])
    torch.manual_seed(0)
    plain = OASISDC(d_max=80.0)
    model = OASISDC(d_max=80.0, anchor_filter=f)
    model.load_state_dict(plain.state_dict())
    image = torch.zeros(1, 3, *depth.shape[-2:])
    image[..., 8:16, 10:20] = 1.0  # the camera sees the box where the see-through return landed: still dropped
    keep_seen = f(sparse, image=image)
    geometric = TrustedAnchors(intrinsics=K_SCENE, use_image=False)
    assert not bool(keep_seen[..., 9, 11]) and torch.equal(geometric(sparse, image=image), keep)
    seen = torch.where(keep_seen, sparse, torch.zeros_like(sparse))  # the model and the prior pass their image on
    torch.testing.assert_close(model(image, sparse, relative).depth, plain(image, seen, relative).depth)
    torch.testing.assert_close(PoissonPrior(d_max=80.0, anchor_filter=f)(relative, sparse, image=image),
                               PoissonPrior(d_max=80.0)(relative, seen))  # fmt: skip
    assert "anchor_filter=TrustedAnchors" in repr(model) and "anchor_filter=" in repr(PoissonPrior(anchor_filter=f))
    sparse = sparse.clone().requires_grad_()
    model(image, sparse, relative).depth.sum().backward()
    assert sparse.grad[..., 9, 11] == 0 and sparse.grad[keep].abs().sum() > 0
    with pytest.raises(TypeError, match="anchor_filter must be a TrustedAnchors"):
        PoissonPrior(anchor_filter=lambda s: s > 0)
    with pytest.raises(TypeError, match="anchor_filter must be a TrustedAnchors"):
        OASISDC(anchor_filter=True)


def test_checkpoint_spec_round_trip():
    from lightning_app.spec import build_model, model_spec_of

    model = OASISDC(d_max=80.0, anchor_filter=TrustedAnchors(window=3, min_parallax=2.0, lidar_offset=(0, -0.1, 0)))
    spec = model_spec_of(model)
    rebuilt = build_model(spec)
    assert repr(rebuilt.anchor_filter) == repr(model.anchor_filter) and rebuilt.anchor_filter.use_image
    geometric = {**spec["anchor_filter"]}
    del geometric["use_image"]  # a checkpoint from before the image cue: the filter it was trained with
    assert not build_model({**spec, "anchor_filter": geometric}).anchor_filter.use_image
    old = {**spec["anchor_filter"], "window": 5}
    del old["min_votes"]  # a checkpoint from before min_votes: the one-vote rule it was trained with
    spec["anchor_filter"] = old
    rebuilt = build_model(spec).anchor_filter
    assert (rebuilt.window, rebuilt.min_votes) == ((5, 5), 1)
    del spec["anchor_filter"]  # a checkpoint from before the option
    assert build_model(spec).anchor_filter is None


def _folder(tmp_path: Path) -> Path:
    import cv2

    depth, sparse = _scene(1, 24, 32)
    for sub in ("rgb", "sparse", "gt"):
        (tmp_path / sub).mkdir()
    rgb = np.random.default_rng(1).integers(0, 256, (24, 32, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "rgb" / "a.png"), cv2.resize(rgb[::4, ::4], (32, 24), interpolation=cv2.INTER_LINEAR))
    cv2.imwrite(str(tmp_path / "sparse" / "a.png"), (sparse[0, 0].numpy() * 256).astype(np.uint16))
    cv2.imwrite(str(tmp_path / "gt" / "a.png"), (depth[0, 0].numpy() * 256).astype(np.uint16))
    return tmp_path


def test_dataset_pipeline(tmp_path):
    from oasis_modules.data import DepthFolder

    root = _folder(tmp_path)
    K = K_SCENE.numpy()
    plain = DepthFolder(root, intrinsics=K)[0]
    sample = DepthFolder(root, intrinsics=K, anchor_filter=True)[0]
    assert int(sample["untrusted"]) == int((plain["sparse"] > 0).sum() - (sample["sparse"] > 0).sum()) >= 1
    assert sample["sparse"][0, 9, 11] == 0 and plain["sparse"][0, 9, 11] > 0
    s, image = plain["sparse"][None], plain["image"][None]  # the sample's own image reaches the filter
    for option, cue in ((True, image), ({"use_image": False}, None)):
        keep = trusted_anchors(s, intrinsics=K_SCENE, image=cue)
        got = DepthFolder(root, intrinsics=K, anchor_filter=option)[0]["sparse"]
        assert torch.equal(got, torch.where(keep, s, torch.zeros_like(s))[0])
    assert not torch.equal(trusted_anchors(s, intrinsics=K_SCENE, image=image), trusted_anchors(s, intrinsics=K_SCENE))
    assert "anchor_filter=TrustedAnchors" in repr(DepthFolder(root, anchor_filter={"window": 3}))
    with pytest.raises(TypeError, match="anchor_filter must be None, a bool"):
        DepthFolder(root, anchor_filter="yes")


def test_cli_complete_option(tmp_path, capsys):
    from lightning_app.commands.complete import complete_main

    root = _folder(tmp_path)
    rel = tmp_path / "rel.npy"
    np.save(rel, (1.0 / _scene(1)[0][0, 0]).numpy())
    args = ["--image", str(root / "rgb/a.png"), "--sparse", str(root / "sparse/a.png"), "--relative", str(rel)]
    assert complete_main([*args, "--out", str(tmp_path / "o.png"), "--anchor-filter", "on"]) == 0
    assert "dropped as seen through foreground edges" in capsys.readouterr().out
    from lightning_app.commands.complete import _read_image, _read_sparse, complete_frame
    from oasis_modules.data._io import read_depth

    image, sparse = _read_image(root / "rgb/a.png"), _read_sparse(root / "sparse/a.png", 256.0)
    relative = torch.from_numpy(np.load(rel)).float()[None, None]
    inside = complete_frame(image, sparse, relative, anchor_filter=TrustedAnchors())  # the filter within the method
    written = torch.from_numpy(read_depth(tmp_path / "o.png", 256.0))
    assert (written - inside[0, 0]).abs().max() <= 1 / 256  # the CLI's own filtered map gives the same depth
    offset = ["--lidar-offset", "0.06", "-0.08", "-0.27"]
    assert complete_main([*args, "--out", str(tmp_path / "g.png"), "--anchor-filter", "geometry", *offset]) == 0
    assert "dropped as seen through foreground edges" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        complete_main([*args, "--out", str(tmp_path / "p.png"), "--lidar-offset", "0", "0", "0"])
    assert "--lidar-offset needs --anchor-filter on" in capsys.readouterr().err


@pytest.mark.skipif(not (SHARED / "kitti_dc").is_dir(), reason="needs ../shared/data/kitti_dc")
def test_real_kitti_frames_prior_improves():
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from real_samples import real_tasks

    for task in real_tasks(sets=("kitti_dc",)):
        s, gt, rel = task["sparse"], task["gt"], task["relative"]
        K = _k(F_KITTI, 596.5593, 149.854)
        keep = trusted_anchors(s, intrinsics=K)
        prior = PoissonPrior(d_max=80.0)
        m = gt > 0

        def rmse(sparse, prior=prior, rel=rel, gt=gt, m=m):
            return float((prior(rel, sparse).clamp(0, 80) - gt)[m].pow(2).mean().sqrt())

        dropped = int((s > 0).sum() - keep.sum())
        assert 0.002 * int((s > 0).sum()) < dropped < 0.03 * int((s > 0).sum())
        assert rmse(torch.where(keep, s, torch.zeros_like(s))) < 0.96 * rmse(s)
        seen = trusted_anchors(s, intrinsics=K, image=task["image"])  # the image cue keeps some, drops none more
        assert bool((keep & ~seen).sum() == 0) and int(seen.sum()) > int(keep.sum())
        assert rmse(torch.where(seen, s, torch.zeros_like(s))) < 0.95 * rmse(s)


def test_lightning_module_option_reaches_the_checkpoint(tmp_path):
    from lightning_app.module import OASISLitModule

    module = OASISLitModule(d_max=80.0, anchor_filter=True)
    assert isinstance(module.model.anchor_filter, TrustedAnchors)
    spec = module.hparams["model_spec"]["anchor_filter"]
    assert (spec["window"], spec["min_votes"]) == ([5, 7], 2)
    restored = OASISLitModule(model_spec=module.hparams["model_spec"])
    assert repr(restored.model.anchor_filter) == repr(module.model.anchor_filter)
    depth, sparse = _scene()
    batch = {"image": torch.rand(2, 3, 24, 32), "sparse": sparse.repeat(2, 1, 1, 1), "gt": depth.repeat(2, 1, 1, 1),
             "relative": (1.0 / depth).repeat(2, 1, 1, 1), "key": ["a", "b"]}  # fmt: skip
    seen, forward = [], module.model.anchor_filter.forward

    def spy(sparse, *args, image=None, **kwargs):
        seen.append(image)
        return forward(sparse, *args, image=image, **kwargs)

    module.model.anchor_filter.forward = spy
    assert torch.isfinite(module.training_step(batch, 0))
    assert seen and all(i is batch["image"] for i in seen)  # the training step filters with the frame's image


def test_kitti_dataset_uses_each_drive_lidar_offset(tmp_path):
    import cv2
    from test_data_kitti import write_calib, write_kitti_tree

    from oasis_modules.data import KITTIDepthCompletion

    drive = "2011_09_26_drive_0001_sync"
    root = write_kitti_tree(tmp_path, drives={drive: 1}, cameras=("image_02",), size=(24, 62), calib=False)
    sparse = np.zeros((24, 62), np.uint16)
    sparse[::2, ::2] = 10 * 256  # a plate 10 m away
    sparse[12, 31] = 30 * 256  # a return from 30 m, projected onto it
    path = root / "data_depth_velodyne" / "train" / drive / "proj_depth" / "velodyne_raw" / "image_02"
    cv2.imwrite(str(next(path.glob("*.png"))), sparse)
    K = np.array([[721.5, 0.0, 30.5], [0.0, 721.5, 11.5], [0.0, 0.0, 1.0]])

    def untrusted(offset):
        velo = np.eye(4)
        velo[:3, 3] = offset
        write_calib(root / drive[:10], K, velo)
        ds = KITTIDepthCompletion(root, "train", cameras=("image_02",), crop_size=None, anchor_filter=True)
        return int(ds[0]["untrusted"])

    assert untrusted((0.06, -0.08, -0.27)) == 1  # KITTI's geometry, from this drive's calibration
    assert untrusted((0.0, 0.0, 0.0)) == 0  # a calibration that puts the LiDAR at the camera centre: no parallax


def test_model_with_the_filter_stays_sync_free(monkeypatch):
    from oasis_modules import _policy

    depth, sparse = _scene()
    model = OASISDC(d_max=80.0, sync_free=True, anchor_filter=TrustedAnchors(intrinsics=K_SCENE)).eval()
    image = torch.rand(1, 3, *depth.shape[-2:])
    with torch.no_grad():
        ref = model(image, sparse, 1 / depth).depth
    monkeypatch.setattr(_policy, "host_reads_allowed", lambda device: False)  # as inside a captured region
    with OpNames() as names, torch.no_grad():
        out = model(image, sparse, 1 / depth).depth
    assert not names.ops & HOST_READS
    torch.testing.assert_close(out, ref)


# --- the image cue -------------------------------------------------------------------------------------------------


def _reference_image(sparse, lab, K, b, window, min_parallax: float, min_votes: int) -> np.ndarray:
    """The image cue, pixel by pixel: where the votes drop q, keep it if its colour is nearer the colour 2 px beyond
    the band of its nearest vote (bilinear, coordinates clamped to the image) than its voters' mean colour."""
    h, w = sparse.shape
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    keep = _reference(sparse, K, b, window, min_parallax, min_votes)
    valid = np.isfinite(sparse) & (sparse > 0)
    ry, rx = window[0] // 2, window[1] // 2

    def sample(x, y):
        x, y = min(max(x, 0.0), w - 1.0), min(max(y, 0.0), h - 1.0)
        x0, y0 = min(int(x), w - 2), min(int(y), h - 2)
        ax, ay = x - x0, y - y0
        return ((1 - ay) * ((1 - ax) * lab[:, y0, x0] + ax * lab[:, y0, x0 + 1])
                + ay * ((1 - ax) * lab[:, y0 + 1, x0] + ax * lab[:, y0 + 1, x0 + 1]))  # fmt: skip

    for y, x in zip(*np.nonzero(valid & ~keep), strict=True):
        zq = float(sparse[y, x])
        gx, gy = fx * (b[0] - b[2] * (x - cx) / fx), fy * (b[1] - b[2] * (y - cy) / fy)
        g = math.hypot(gx, gy)
        voters = []
        for yy in range(max(0, y - ry), min(h, y + ry + 1)):
            for xx in range(max(0, x - rx), min(w, x + rx + 1)):
                if valid[yy, xx] and sparse[yy, xx] < zq:
                    zn = float(sparse[yy, xx])
                    if (zq - zn) / ((zq - b[2]) * zn) * g >= min_parallax:
                        voters.append((yy, xx, zn))
        zn = min(v[2] for v in voters)
        reach = (zq - zn) / ((zq - b[2]) * zn) * g + 2.0
        beyond = sample(x + reach * gx / g, y + reach * gy / g)
        mean = np.mean([lab[:, yy, xx] for yy, xx, _ in voters], axis=0)
        keep[y, x] = np.sum((beyond - lab[:, y, x]) ** 2) < np.sum((mean - lab[:, y, x]) ** 2)
    return keep


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_image_cue_matches_numpy_transcription(seed):
    from kornia.color import rgb_to_lab
    from kornia.filters import box_blur

    sparse = _random_sparse(seed, 16, 20, 0.4)
    g = torch.Generator().manual_seed(seed + 10)
    image = torch.nn.functional.interpolate(torch.rand(1, 3, 4, 5, generator=g), size=(16, 20), mode="bilinear")
    K, b = _k(F_KITTI, 9.0, 7.5), (0.05, -0.1, -0.3)
    got = trusted_anchors(sparse, lidar_offset=b, intrinsics=K, image=image)
    lab = rgb_to_lab(box_blur(image, (3, 3)))[0].double().numpy()  # the documented colours: 3x3 box, CIE Lab
    want = _reference_image(sparse[0, 0].double().numpy(), lab, K.double().numpy(), b, (5, 7), 1.0, 2)
    np.testing.assert_array_equal(got[0, 0].numpy(), want)
    plain = trusted_anchors(sparse, lidar_offset=b, intrinsics=K)
    assert bool((got & ~plain).any()) and bool((plain & ~got).sum() == 0)  # it only keeps what the votes drop


def _wall_over_plate(edge_row: int):
    """A wall 30 m away seen by the LiDAR on rows 0-4, a plate 10 m away on rows 6-8; the camera sees the plate
    (white) from ``edge_row`` down and the wall (dark) above."""
    sparse = torch.zeros(1, 1, 9, 9)
    sparse[..., 0:5:2, ::2] = 30.0
    sparse[..., 6::2, ::2] = 10.0
    image = torch.full((1, 3, 9, 9), 0.1)
    image[..., edge_row:, :] = 0.9
    return sparse, image


def test_image_cue_tells_a_see_through_return_from_a_correct_one():
    K = _k(F_KITTI, 4.0, 4.0)
    sparse, above = _wall_over_plate(5)  # the camera sees the wall at row 4: its returns there are correct
    assert not trusted_anchors(sparse, intrinsics=K)[..., 4, :].any()  # the votes alone drop them
    assert trusted_anchors(sparse, intrinsics=K, image=above)[..., 4, ::2].all()
    _, below = _wall_over_plate(3)  # the plate reaches row 3: row 4's wall returns were seen past its edge
    assert not trusted_anchors(sparse, intrinsics=K, image=below)[..., 4, :].any()
    grey = below.mean(1, keepdim=True)  # one channel: the lightness
    assert torch.equal(trusted_anchors(sparse, intrinsics=K, image=grey), trusted_anchors(sparse, intrinsics=K,
                                                                                         image=below))  # fmt: skip
    flat = torch.full_like(above, 0.5)  # no colour difference: the votes decide (a tie never keeps)
    assert torch.equal(trusted_anchors(sparse, intrinsics=K, image=flat), trusted_anchors(sparse, intrinsics=K))
    nan = above.clone()
    nan[..., 3:6, :] = float("nan")  # a non-finite image keeps the votes' decision, never an error or a NaN
    assert torch.equal(trusted_anchors(sparse, intrinsics=K, image=nan), trusted_anchors(sparse, intrinsics=K))
    assert torch.equal(trusted_anchors(sparse, lidar_offset=None, image=below), sparse > 0)


def test_image_cue_batched_typed_and_without_host_reads():
    (s1, i1), (s2, i2) = _wall_over_plate(5), _wall_over_plate(3)
    s2 = s2.clone()
    s2[..., 6, 0] = 0.0  # a different count per sample
    Ks = torch.stack([_k(F_KITTI, 4.0, 4.0), _k(600.0, 4.5, 3.5)])
    both = trusted_anchors(torch.cat([s1, s2]), intrinsics=Ks, image=torch.cat([i1, i2]))
    one = [trusted_anchors(s, intrinsics=k, image=i) for s, k, i in zip((s1, s2), Ks, (i1, i2), strict=True)]
    assert torch.equal(both, torch.cat(one)) and not torch.equal(one[0], one[1])
    wide = torch.zeros(1, 3, 9, 18)
    wide[..., ::2] = i1  # a non-contiguous image; a float64 sparse map with a float32 image
    assert torch.equal(trusted_anchors(s1.double(), intrinsics=Ks[0], image=wide[..., ::2]), one[0])
    sparse = s1.clone().requires_grad_()
    image = i1.clone().requires_grad_()
    with OpNames() as names:
        keep = trusted_anchors(sparse, intrinsics=Ks[0], image=image)
    assert not keep.requires_grad  # (one host read: the image's range check)
    with mock.patch("oasis_modules._policy.host_reads_allowed", return_value=False), OpNames() as names:
        trusted_anchors(sparse, intrinsics=Ks[0], image=image)  # as while compiling or capturing a CUDA graph
    assert not names.ops & HOST_READS


def test_image_cue_errors_name_the_argument():
    s = _random_sparse(0)
    with pytest.raises(ValueError, match=r"image must have shape \(1, 3, 14, 18\) \(or one channel\) like sparse, "
                                         r"got \(1, 3, 14, 17\); without the image cue: image=None or "
                                         r"use_image=False"):  # fmt: skip
        trusted_anchors(s, image=torch.rand(1, 3, 14, 17))
    with pytest.raises(ValueError, match=r"image must have shape .*, got \(1, 2, 14, 18\)"):
        trusted_anchors(s, image=torch.rand(1, 2, 14, 18))
    with pytest.raises(ValueError, match=r"image must have shape \(1, 3, 14, 18\) .*, got \(2, 3, 14, 18\)"):
        trusted_anchors(s, image=torch.rand(2, 3, 14, 18))
    with pytest.raises(TypeError, match=r"image must be a floating \(B, 3, H, W\) tensor in \[0, 1\] \(or None\), "
                                        r"got a torch.uint8 tensor"):  # fmt: skip
        trusted_anchors(s, image=torch.zeros(1, 3, 14, 18, dtype=torch.uint8))
    with pytest.raises(TypeError, match="image must be .*, got ndarray"):
        trusted_anchors(s, image=np.zeros((1, 3, 14, 18)))
    with pytest.raises(TypeError, match="use_image must be a bool, got str"):
        TrustedAnchors(use_image="yes")


def test_module_passes_the_image_only_with_use_image():
    K = _k(F_KITTI, 4.0, 4.0)
    sparse, above = _wall_over_plate(5)
    on, off = TrustedAnchors(intrinsics=K), TrustedAnchors(intrinsics=K, use_image=False)
    assert torch.equal(on(sparse, image=above), trusted_anchors(sparse, intrinsics=K, image=above))
    assert torch.equal(off(sparse, image=above), trusted_anchors(sparse, intrinsics=K))
    assert torch.equal(on(sparse), off(sparse))
    assert "use_image=True" in repr(on) and "use_image=False" in repr(off)


def test_model_with_a_non_rgb_head_needs_the_filter_without_the_image():
    from lightning_app.module import OASISLitModule
    from oasis_modules import ResidualHead

    with pytest.raises(ValueError, match=r"anchor_filter's image cue reads an RGB or grey image, but the head takes 4 "
                                         r"image channels: give TrustedAnchors\(use_image=False\)"):  # fmt: skip
        OASISDC(head=ResidualHead(4, d_max=80.0), anchor_filter=TrustedAnchors(intrinsics=K_SCENE))
    depth, sparse = _scene()
    model = OASISDC(head=ResidualHead(4, d_max=80.0), anchor_filter=TrustedAnchors(intrinsics=K_SCENE, use_image=False))
    assert torch.isfinite(model(torch.rand(1, 4, 24, 32), sparse, 1 / depth).depth).all()
    module = OASISLitModule(model=OASISDC(head=ResidualHead(4, d_max=80.0)), anchor_filter=True)
    assert not module.model.anchor_filter.use_image  # the Lightning option picks the rule the head can feed
    assert OASISLitModule(d_max=80.0, anchor_filter=True).model.anchor_filter.use_image


def test_image_cue_copies_no_host_data(monkeypatch):
    """The cue builds no tensor from Python data (on CUDA a host-to-device copy, which a CUDA graph cannot capture)."""
    sparse, image = _wall_over_plate(5)
    want = trusted_anchors(sparse, intrinsics=_k(F_KITTI, 4.0, 4.0), image=image)
    K = _k(F_KITTI, 4.0, 4.0)

    def refuse(*args, **kwargs):
        raise AssertionError("a tensor made from host data")

    for name in ("tensor", "as_tensor", "from_numpy"):
        monkeypatch.setattr(torch, name, refuse)
    assert torch.equal(trusted_anchors(sparse, image=image, intrinsics=K), want)
    batch = trusted_anchors(sparse.expand(4, 1, 9, 9), image=image.expand(4, 3, 9, 9), intrinsics=K)
    assert torch.equal(batch[:1], want)


def test_an_image_outside_0_1_is_refused_wherever_the_filter_takes_one():
    """One rule for every image the package takes: a 0-255 image is refused, as OASISDC refuses it."""
    depth, sparse = _scene()
    relative = 1.0 / depth
    f = TrustedAnchors(intrinsics=K_SCENE)
    image = torch.zeros(1, 3, *depth.shape[-2:])
    image[..., 8:16, 10:20] = 255.0
    pattern = r"image must be in \[0, 1\], but 240 value\(s\) lie outside it \(values in \[0, 255\]\) \(it looks like "
    calls = {
        "trusted_anchors": lambda: trusted_anchors(sparse, intrinsics=K_SCENE, image=image),
        "TrustedAnchors": lambda: f(sparse, image=image),
        "PoissonPrior": lambda: PoissonPrior(d_max=80.0, anchor_filter=f)(relative, sparse, image=image),
        "OASISDC": lambda: OASISDC(d_max=80.0, anchor_filter=f)(image, sparse, relative),
    }
    for name, call in calls.items():
        with pytest.raises(ValueError, match=pattern):
            call()
            pytest.fail(f"{name} took a 0-255 image")
    image[..., 9, 11] = float("nan")  # a non-finite pixel leaves the votes' decision there: not a range error
    image[..., 8:16, 10:20] = 1.0 + 1e-4  # within the slack
    trusted_anchors(sparse, intrinsics=K_SCENE, image=image)
    TrustedAnchors(intrinsics=K_SCENE, use_image=False)(sparse, image=image * 255)  # no image cue: not read
