import numpy as np
import pytest
import torch
from _poisson_reference import laplacian_system
from _scenes import lidar_rows, smooth_depth, uniform_points
from scipy import ndimage

from oasis_modules.baselines import laplace_fill, morphological_fill, nearest_fill


def test_nearest_fill_matches_scipy_distance_transform():
    mask = uniform_points(40, 60, 80, seed=1)
    depth = smooth_depth(40, 60, dtype=torch.float32)
    sparse = torch.where(mask, depth, torch.zeros_like(depth))
    out = nearest_fill(sparse)[0, 0].numpy()
    dist, (iy, ix) = ndimage.distance_transform_edt(~mask[0, 0].numpy(), return_indices=True)
    assert (out == sparse[0, 0].numpy()[iy, ix]).mean() > 0.97
    # where the chamfer mask picks another anchor, that anchor is (almost) as near as the nearest one
    ys, xs = np.nonzero(mask[0, 0].numpy())
    vals = sparse[0, 0].numpy()[ys, xs]
    assert len(np.unique(vals)) == len(vals)
    pos = {v: (y, x) for v, y, x in zip(vals, ys, xs, strict=True)}
    yy, xx = np.mgrid[:40, :60]
    got = np.array(
        [[np.hypot(yy[i, j] - pos[out[i, j]][0], xx[i, j] - pos[out[i, j]][1]) for j in range(60)] for i in range(40)]
    )
    assert (got <= dist * 1.03 + 0.05).all()


def test_nearest_fill_keeps_anchors_and_batches():
    s = torch.zeros(2, 1, 10, 12, dtype=torch.float64)
    s[0, 0, 2, 3], s[1, 0, 7, 7] = 4.0, 9.0
    out = nearest_fill(s)
    assert out.dtype == torch.float64
    assert bool((out[0] == 4.0).all()) and bool((out[1] == 9.0).all())


def test_laplace_fill_matches_a_sparse_direct_solve_with_a_free_border():
    h, w = 30, 40
    mask = lidar_rows(h, w, lines=6)
    depth = smooth_depth(h, w)
    sparse = torch.where(mask, depth, torch.zeros_like(depth))
    out = laplace_fill(sparse, tol=1e-12)
    # reference: graph Laplacian of the image grid (free border), Dirichlet at the anchors
    m = mask[0, 0].numpy()
    n = h * w
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve

    idx = np.arange(n).reshape(h, w)
    rows, cols = [], []
    for a, b in ((idx[:, :-1], idx[:, 1:]), (idx[:-1, :], idx[1:, :])):
        rows += [a.ravel(), b.ravel()]
        cols += [b.ravel(), a.ravel()]
    adj = sp.csr_matrix((np.ones(sum(r.size for r in rows)), (np.concatenate(rows), np.concatenate(cols))), (n, n))
    lap = sp.diags(np.asarray(adj.sum(1)).ravel()) - adj
    u = ~m.ravel()
    s = sparse[0, 0].numpy().ravel()
    x = s.copy()
    x[u] = spsolve(lap[u][:, u].tocsc(), -lap[u][:, ~u] @ s[~u])
    np.testing.assert_allclose(out[0, 0].numpy().ravel(), x, atol=1e-8)
    assert laplacian_system(np.ones((3, 3), bool))[0].shape == (9, 9)


def test_laplace_fill_reproduces_linear_ramps_and_anchors():
    s = torch.zeros(1, 1, 9, 11)
    s[..., 0], s[..., -1] = 2.0, 7.0
    out = laplace_fill(s)
    torch.testing.assert_close(out[0, 0, 4], torch.linspace(2.0, 7.0, 11), atol=1e-4, rtol=0)
    assert torch.equal(out[..., 0], s[..., 0])


def test_morphological_fill_is_dense_near_the_data_and_keeps_the_scale():
    h, w = 60, 120
    mask = lidar_rows(h, w, lines=12)
    depth = smooth_depth(h, w, dtype=torch.float32)
    sparse = torch.where(mask, depth, torch.zeros_like(depth))
    out = morphological_fill(sparse)
    assert bool((out > 0).all())
    err = (out - depth).abs().mean() / depth.mean()
    assert float(err) < 0.1


@pytest.mark.parametrize("fn", [nearest_fill, laplace_fill])
def test_no_valid_pixel_is_an_error(fn):
    s = torch.zeros(2, 1, 5, 5)
    s[0, 0, 2, 2] = 1.0
    with pytest.raises(ValueError, match=r"sample\(s\) \[1\] have none"):
        fn(s)
