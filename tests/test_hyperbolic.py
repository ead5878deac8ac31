import numpy as np
import pytest
import torch

from oasis_modules.hyperbolic import BALL_EPS, expmap0, logmap0, mobius_add, poincare_distance, project


# ------------------------------------------------------------------ an independent numpy implementation (float64)
def np_mobius_add(x, y, c):
    xy = np.sum(x * y, -1, keepdims=True)
    x2 = np.sum(x * x, -1, keepdims=True)
    y2 = np.sum(y * y, -1, keepdims=True)
    return ((1 + 2 * c * xy + c * y2) * x + (1 - c * x2) * y) / (1 + 2 * c * xy + c**2 * x2 * y2)


def np_distance(x, y, c):
    """The Möbius / artanh form, d = 2 / sqrt(c) artanh(sqrt(c) |(-x) + y|): a different formula from the code's."""
    n = np.linalg.norm(np_mobius_add(-x, y, c), axis=-1)
    return 2 / np.sqrt(c) * np.arctanh(np.sqrt(c) * n)


def np_expmap0(v, c):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.tanh(np.sqrt(c) * n) * v / (np.sqrt(c) * n)


def _points(n=64, dim=5, c=1.0, radius=0.9, seed=0):
    """Random points of the ball of curvature -c, with sqrt(c)|x| up to ``radius``."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, dim))
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    return x * rng.uniform(0, radius, size=(n, 1)) / np.sqrt(c)


@pytest.mark.parametrize("c", [0.1, 1.0, 3.7])
def test_distance_matches_numpy_float64(c):
    x, y = _points(c=c, seed=1), _points(c=c, seed=2)
    ours = poincare_distance(torch.from_numpy(x), torch.from_numpy(y), c).numpy()
    np.testing.assert_allclose(ours, np_distance(x, y, c), rtol=1e-10, atol=1e-12)


def test_distance_matches_numpy_float32_near_the_edge():
    c = 2.0
    x, y = _points(c=c, radius=0.99, seed=3), _points(c=c, radius=0.99, seed=4)
    ours = poincare_distance(torch.from_numpy(x).float(), torch.from_numpy(y).float(), c).double().numpy()
    np.testing.assert_allclose(ours, np_distance(x, y, c), rtol=2e-4)


def test_mobius_add_and_expmap0_match_numpy():
    c = 0.7
    x, y = _points(c=c, seed=5), _points(c=c, seed=6)
    np.testing.assert_allclose(
        mobius_add(torch.from_numpy(x), torch.from_numpy(y), c).numpy(), np_mobius_add(x, y, c), rtol=1e-12
    )
    v = np.random.default_rng(7).normal(size=(32, 4))
    np.testing.assert_allclose(expmap0(torch.from_numpy(v), c).numpy(), np_expmap0(v, c), rtol=1e-12)


def test_distance_is_the_mobius_form():
    c = torch.tensor(1.3, dtype=torch.float64)
    x, y = torch.from_numpy(_points(c=1.3, seed=8)), torch.from_numpy(_points(c=1.3, seed=9))
    via_mobius = 2 / c.sqrt() * torch.atanh(c.sqrt() * mobius_add(-x, y, c).norm(dim=-1))
    torch.testing.assert_close(poincare_distance(x, y, c), via_mobius, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_symmetric_and_zero_on_the_diagonal(dtype):
    x = torch.from_numpy(_points(seed=10)).to(dtype)
    y = torch.from_numpy(_points(seed=11)).to(dtype)
    assert torch.equal(poincare_distance(x, y), poincare_distance(y, x))
    assert torch.equal(poincare_distance(x, x), torch.zeros(x.shape[0], dtype=dtype))
    assert bool((poincare_distance(x, y) > 0).all())
    # pairwise matrix: symmetric, zero diagonal
    d = poincare_distance(x[:, None], x[None, :])
    assert torch.equal(d, d.T) and torch.equal(d.diagonal(), torch.zeros(x.shape[0], dtype=dtype))


def test_triangle_inequality():
    x, y, z = (torch.from_numpy(_points(seed=s)) for s in (12, 13, 14))
    assert bool((poincare_distance(x, z) <= poincare_distance(x, y) + poincare_distance(y, z) + 1e-12).all())


def test_small_curvature_approaches_twice_the_euclidean_distance():
    u = torch.from_numpy(np.random.default_rng(15).normal(size=(20, 3)))
    v = torch.from_numpy(np.random.default_rng(16).normal(size=(20, 3)))
    euclid = (u - v).norm(dim=-1)
    errors = []
    for c in (1e-2, 1e-4, 1e-6, 1e-8):
        d = poincare_distance(expmap0(u, c), expmap0(v, c), c)
        errors.append(float(((d - 2 * euclid).abs() / euclid).max()))
    assert errors == sorted(errors, reverse=True)  # monotone convergence
    assert errors[-1] < 1e-7
    torch.testing.assert_close(mobius_add(u, v, 1e-12), u + v, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(expmap0(u, 1e-12), u, rtol=1e-10, atol=1e-12)


def test_expmap0_logmap0_round_trip_and_origin():
    v = torch.from_numpy(np.random.default_rng(17).normal(size=(10, 6)) * 0.5)
    for c in (0.5, 1.0, 4.0):
        torch.testing.assert_close(logmap0(expmap0(v, c), c), v, rtol=1e-9, atol=1e-12)
    zero = torch.zeros(3, 4, dtype=torch.float64)
    assert torch.equal(expmap0(zero, 1.0), zero) and torch.equal(logmap0(zero, 1.0), zero)


def test_project_keeps_points_inside_and_leaves_inner_points_alone():
    c = 2.5
    for dtype in (torch.float32, torch.float64):
        far = torch.randn(100, 4, dtype=dtype) * 100
        inside = project(far, c)
        limit = (1 - BALL_EPS[dtype]) / c**0.5
        assert bool((inside.norm(dim=-1) <= limit * (1 + 1e-6)).all())
        near = torch.randn(100, 4, dtype=dtype)
        near = near / near.norm(dim=-1, keepdim=True) * 0.5 / c**0.5
        assert torch.equal(project(near, c), near)
    # expmap0 of huge vectors stays in the ball and gives finite distances
    big = torch.randn(50, 8) * 1e4
    h = expmap0(big, c)
    assert bool((c * h.square().sum(-1) < 1).all())
    assert bool(torch.isfinite(poincare_distance(h, h.flip(0), c)).all())


def test_finite_values_and_gradients_at_the_origin_the_diagonal_and_the_edge():
    for dtype in (torch.float32, torch.float64):
        v = torch.zeros(4, 3, dtype=dtype, requires_grad=True)
        expmap0(v, 1.0).sum().backward()
        torch.testing.assert_close(v.grad, torch.ones_like(v))  # Jacobian of expmap0 at 0 is the identity
        x = torch.randn(6, 3, dtype=dtype)
        x = (x / x.norm(dim=-1, keepdim=True) * (1 - BALL_EPS[dtype])).requires_grad_()  # on the margin
        y = x.detach().clone().requires_grad_()
        d = poincare_distance(x, y, 1.0) + poincare_distance(x, torch.zeros_like(x), 1.0)
        d.sum().backward()
        assert torch.isfinite(d).all() and torch.isfinite(x.grad).all() and torch.isfinite(y.grad).all()
        # points outside the ball: clamped, still finite
        out = torch.full((2, 3), 5.0, dtype=dtype, requires_grad=True)
        poincare_distance(out, -out.detach(), 1.0).sum().backward()
        assert torch.isfinite(out.grad).all()


def test_gradcheck_float64():
    torch.manual_seed(0)
    x = (0.4 * torch.randn(5, 3, dtype=torch.float64)).requires_grad_()
    y = (0.4 * torch.randn(5, 3, dtype=torch.float64)).requires_grad_()
    v = torch.randn(5, 3, dtype=torch.float64, requires_grad=True)
    c = torch.tensor(0.8, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b, k: poincare_distance(a, b, k), (x, y, c))
    assert torch.autograd.gradcheck(lambda a, b, k: mobius_add(a, b, k), (x, y, c))
    assert torch.autograd.gradcheck(lambda a, k: expmap0(a, k), (v, c))
    assert torch.autograd.gradcheck(lambda a, k: logmap0(a, k), (x, c))
    assert torch.autograd.gradcheck(lambda a, k: project(a, k), (3 * x.detach().requires_grad_(), c))
    assert torch.autograd.gradgradcheck(lambda a, b: poincare_distance(a, b, 0.8), (x, y))


def test_channel_dim_keepdim_and_broadcasting():
    x = torch.randn(2, 4, 5, 6) * 0.2
    y = torch.randn(2, 4, 1, 1) * 0.2
    d = poincare_distance(x, y, 1.0, dim=1, keepdim=True)
    assert d.shape == (2, 1, 5, 6)
    ref = poincare_distance(x.movedim(1, -1), y.movedim(1, -1), 1.0)
    torch.testing.assert_close(d[:, 0], ref)
    # a tensor curvature per sample, broadcasting with dim of size 1
    c = torch.tensor([0.5, 2.0]).view(2, 1, 1, 1)
    d2 = poincare_distance(x, y, c, dim=1)
    torch.testing.assert_close(d2[1], poincare_distance(x[1], y[1], 2.0, dim=0))


@pytest.mark.parametrize("half", [torch.float16, torch.bfloat16])
def test_half_inputs_and_autocast_compute_in_float32(half):
    x = torch.from_numpy(_points(seed=18)).float()
    y = torch.from_numpy(_points(seed=19)).float()
    ref = poincare_distance(x, y, 1.0)
    low = poincare_distance(x.to(half), y.to(half), 1.0)
    assert low.dtype == torch.float32
    torch.testing.assert_close(low, poincare_distance(x.to(half).float(), y.to(half).float(), 1.0))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        inside = poincare_distance(x, y, 1.0)
        assert expmap0(x, 1.0).dtype == torch.float32 and mobius_add(x, y, 1.0).dtype == torch.float32
    assert inside.dtype == torch.float32
    torch.testing.assert_close(inside, ref)


def test_bad_curvature_and_types():
    x = torch.zeros(3)
    for bad in (0.0, -1.0, float("inf"), float("nan"), True):
        with pytest.raises(ValueError, match="c must be a positive finite number"):
            poincare_distance(x, x, bad)
    with pytest.raises(TypeError, match="floating point tensors"):
        expmap0(torch.zeros(3, dtype=torch.int64))
    with pytest.raises(TypeError, match="must be a torch.Tensor"):
        mobius_add([0.0], x)
