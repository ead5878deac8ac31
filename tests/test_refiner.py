import math

import numpy as np
import pytest
import torch

from oasis_modules.refiner import HyperbolicAffinityRefiner, RefinerExtras


def _inputs(b=2, c=6, h=9, w=11, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    features = torch.randn(b, c, h, w, generator=g, dtype=dtype)
    init = 2.0 + 6.0 * torch.rand(b, 1, h, w, generator=g, dtype=dtype)
    sparse = torch.where(
        torch.rand(b, 1, h, w, generator=g) < 0.2,
        1.0 + 8.0 * torch.rand(b, 1, h, w, generator=g, dtype=dtype),
        torch.zeros(b, 1, h, w, dtype=dtype),
    )
    return features, init, sparse


def _randomise(refiner, seed=1, scale=0.25):
    """Give every parameter a generic value (the gate and alpha layers start at zero)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in refiner.parameters():
            p.copy_(scale * torch.randn(p.shape, generator=g, dtype=p.dtype))
    return refiner


# ------------------------------------------------------------------------------------- a naive reference
def _np_dist(x, y, c):
    """Poincaré distance, Möbius form, float64 numpy; x, y (E,)."""
    xy, x2, y2 = x @ y, x @ x, y @ y
    mx = -x
    num = (1 - 2 * c * xy + c * y2) * mx + (1 - c * x2) * y
    den = 1 - 2 * c * xy + c**2 * x2 * y2
    return 2 / math.sqrt(c) * math.atanh(math.sqrt(c) * np.linalg.norm(num / den))


def _reference(refiner, features, init, sparse, steps):
    """Pixel-by-pixel float64 transcription of the refiner's equations."""
    with torch.no_grad():
        f = features.double()
        v = torch.nn.functional.conv2d(f, refiner.embed.weight.double(), refiner.embed.bias.double()).numpy()
        c = float(refiner.curvature)
        taus = refiner.temperatures.double().numpy()
        if refiner.gate is not None:
            logits = torch.nn.functional.conv2d(f, refiner.gate.weight.double(), refiner.gate.bias.double(), padding=1)
            gates = torch.softmax(logits, 1).numpy()
        else:
            gates = np.ones((f.shape[0], 1, *f.shape[-2:]))
        alpha = torch.sigmoid(
            torch.nn.functional.conv2d(f, refiner.alpha.weight.double(), refiner.alpha.bias.double())
        ).numpy()
    b, _, h, w = features.shape
    d0 = init.double().numpy()
    s = sparse.double().numpy()
    m = (s > 0).astype(np.float64)
    out = np.empty_like(d0)
    for bi in range(b):
        emb = np.empty((h, w, v.shape[1]))
        for y in range(h):
            for x in range(w):
                vec = v[bi, :, y, x]
                n = np.linalg.norm(vec)
                emb[y, x] = np.tanh(math.sqrt(c) * n) * vec / (math.sqrt(c) * n)
        kernels = []  # per pixel: list of (neighbour coords, weight) of the combined kernel
        for y in range(h):
            row = []
            for x in range(w):
                combined = {}
                for ki, k in enumerate(refiner.kernel_sizes):
                    r = k // 2
                    nbrs = [
                        (y + dy, x + dx)
                        for dy in range(-r, r + 1)
                        for dx in range(-r, r + 1)
                        if 0 <= y + dy < h and 0 <= x + dx < w
                    ]
                    logit = np.array([-_np_dist(emb[y, x], emb[q], c) / taus[ki] for q in nbrs])
                    a = np.exp(logit - logit.max())
                    a /= a.sum()
                    for q, aq in zip(nbrs, a, strict=True):
                        combined[q] = combined.get(q, 0.0) + gates[bi, ki, y, x] * aq
                row.append(combined)
            kernels.append(row)
        depth = d0[bi, 0].copy()
        for _ in range(steps):
            new = np.empty_like(depth)
            for y in range(h):
                for x in range(w):
                    mixed = sum(wq * (d0[bi, 0, y, x] if q == (y, x) else depth[q]) for q, wq in kernels[y][x].items())
                    am = alpha[bi, 0, y, x] * m[bi, 0, y, x]
                    new[y, x] = (1 - am) * mixed + am * s[bi, 0, y, x]
            depth = new
        out[bi, 0] = np.clip(depth, 0, refiner.d_max)
    return out


_GRAD_MODES = {"graph": torch.enable_grad, "no_grad": torch.no_grad, "inference_mode": torch.inference_mode}


@pytest.mark.parametrize("mode", list(_GRAD_MODES))
@pytest.mark.parametrize("kernel_sizes", [(3, 5), (3,), (5, 1, 3)])
def test_matches_a_naive_pixel_loop(kernel_sizes, mode):
    # without a graph the propagation refills one padded buffer in place; with one it builds a new map per step
    torch.manual_seed(0)
    refiner = _randomise(HyperbolicAffinityRefiner(4, kernel_sizes=kernel_sizes, iterations=3, embed_dim=3))
    features, init, sparse = _inputs(b=2, c=4, h=5, w=7)
    with _GRAD_MODES[mode]():
        ours = refiner(features, init, sparse)
    assert ours.requires_grad == (mode == "graph")
    np.testing.assert_allclose(
        ours.detach().double().numpy(), _reference(refiner, features, init, sparse, 3), rtol=2e-5
    )
    with _GRAD_MODES[mode]():
        ours64 = refiner.double()(features.double(), init.double(), sparse.double())
    assert ours64.dtype == torch.float64
    np.testing.assert_allclose(ours64.detach().numpy(), _reference(refiner, features, init, sparse, 3), rtol=1e-10)


# ------------------------------------------------------------------------------------- contracts
def test_zero_iterations_return_init_exactly():
    features, init, sparse = _inputs()
    refiner = _randomise(HyperbolicAffinityRefiner(6, iterations=0))
    assert torch.equal(refiner(features, init, sparse), init)
    refiner6 = _randomise(HyperbolicAffinityRefiner(6, iterations=6))
    assert torch.equal(refiner6(features, init, sparse, iterations=0), init)
    out, extras = refiner(features, init, sparse, return_extras=True)
    assert torch.equal(out, init) and isinstance(extras, RefinerExtras)


@pytest.mark.parametrize("steps", [1, 2, 7, 30])
def test_a_constant_field_stays_constant(steps):
    features, _, sparse = _inputs(h=13, w=10)
    refiner = _randomise(HyperbolicAffinityRefiner(6, kernel_sizes=(3, 5, 7), iterations=steps))
    const = torch.full((2, 1, 13, 10), 3.25)
    anchors = torch.where(sparse > 0, const, torch.zeros_like(const))
    for s in (anchors, torch.zeros_like(const)):
        out = refiner(features, const, s)
        torch.testing.assert_close(out, const, rtol=1e-6, atol=0)  # also at the border and the corners


def test_affinity_rows_sum_to_one_and_see_only_valid_neighbours():
    features, init, sparse = _inputs(h=6, w=8)
    refiner = _randomise(HyperbolicAffinityRefiner(6, kernel_sizes=(3, 7)))
    _, extras = refiner(features, init, sparse, return_extras=True)
    weights = extras.affinity
    assert weights.shape == (2, 49, 6, 8)
    torch.testing.assert_close(weights.sum(1), torch.ones(2, 6, 8), rtol=1e-6, atol=1e-6)
    assert bool((weights >= 0).all())
    torch.testing.assert_close(extras.gates.sum(1), torch.ones(2, 6, 8))
    win = weights.view(2, 7, 7, 6, 8)
    for i, dy in enumerate(range(-3, 4)):
        for j, dx in enumerate(range(-3, 4)):
            ys = torch.arange(6) + dy
            xs = torch.arange(8) + dx
            outside = ((ys < 0) | (ys >= 6)).view(6, 1) | ((xs < 0) | (xs >= 8)).view(1, 8)
            assert bool((win[:, i, j][:, outside] == 0).all()), (dy, dx)  # exactly 0: no padding leaks in
            assert bool((win[:, i, j][:, ~outside] > 0).all()), (dy, dx)


def test_the_window_part_of_each_kernel():
    # with a single 3x3 kernel inside a 7x7 window of another, the weight outside the 3x3 block is sigma_7 * (mass)
    features, init, sparse = _inputs(h=8, w=8)
    refiner = _randomise(HyperbolicAffinityRefiner(6, kernel_sizes=(3, 7)))
    weights, gates = refiner.affinity(features)
    win = weights.view(2, 7, 7, 8, 8)
    outer = win.sum((1, 2)) - win[:, 2:5, 2:5].sum((1, 2))
    assert bool((outer <= gates[:, 1] + 1e-6).all())  # only the 7x7 kernel reaches there
    inner = win[:, 2:5, 2:5].sum((1, 2))
    assert bool((inner >= gates[:, 0] - 1e-6).all())  # all of the 3x3 kernel's mass, plus some of the 7x7's


def test_alpha_one_reproduces_the_lidar_exactly():
    features, init, sparse = _inputs()
    refiner = _randomise(HyperbolicAffinityRefiner(6, iterations=4))
    with torch.no_grad():
        refiner.alpha.weight.zero_()
        refiner.alpha.bias.fill_(100.0)  # sigmoid(100) == 1.0 in float32 and float64
    out, extras = refiner(features, init, sparse, return_extras=True)
    m = sparse > 0
    assert bool((extras.alpha == 1).all())
    assert torch.equal(out[m], sparse[m])


def test_output_is_clamped_and_non_finite_missing_values_are_ignored():
    features, init, sparse = _inputs()
    refiner = _randomise(HyperbolicAffinityRefiner(6, iterations=3, d_max=5.0))
    with torch.no_grad():
        refiner.alpha.bias.fill_(100.0)
        refiner.alpha.weight.zero_()
    far = torch.where(sparse > 0, sparse + 10.0, torch.full_like(sparse, float("nan")))
    out = refiner(features, init, far)
    assert torch.isfinite(out).all() and float(out.detach().max()) <= 5.0 and float(out.detach().min()) >= 0.0
    neg = torch.where(sparse > 0, sparse, torch.full_like(sparse, -1.0))  # negative = missing
    torch.testing.assert_close(refiner(features, init, neg), refiner(features, init, sparse))
    inf = torch.where(sparse > 0, sparse, torch.full_like(sparse, float("inf")))
    torch.testing.assert_close(refiner(features, init, inf), refiner(features, init, sparse))


def test_untrained_defaults():
    refiner = HyperbolicAffinityRefiner(6, alpha_init=0.25, curvature_init=2.0, tau_init=0.5)
    features, init, sparse = _inputs()
    _, extras = refiner(features, init, sparse, return_extras=True)
    torch.testing.assert_close(extras.alpha, torch.full_like(extras.alpha, 0.25))
    torch.testing.assert_close(extras.gates, torch.full_like(extras.gates, 1 / 3))
    torch.testing.assert_close(refiner.curvature, torch.tensor(2.0))
    torch.testing.assert_close(refiner.temperatures, torch.full((3,), 0.5))
    assert "kernel_sizes=(3, 5, 7)" in repr(refiner)


def test_single_kernel_has_no_gate():
    refiner = HyperbolicAffinityRefiner(6, kernel_sizes=(5,))
    assert refiner.gate is None
    features, init, sparse = _inputs()
    _, extras = refiner(features, init, sparse, return_extras=True)
    assert torch.equal(extras.gates, torch.ones(2, 1, 9, 11))


def test_samples_are_independent_and_any_size_works():
    refiner = _randomise(HyperbolicAffinityRefiner(6, iterations=3))
    features, init, sparse = _inputs(b=3, h=4, w=3)  # smaller than the 7x7 window
    both = refiner(features, init, sparse)
    for i in range(3):
        torch.testing.assert_close(both[i : i + 1], refiner(features[i : i + 1], init[i : i + 1], sparse[i : i + 1]))
    one = _inputs(b=1, h=1, w=1)
    assert refiner(*one).shape == (1, 1, 1, 1)


def test_gradients_reach_every_parameter_and_the_inputs():
    refiner = HyperbolicAffinityRefiner(6, iterations=3)  # the default initialisation
    features, init, sparse = _inputs()
    features.requires_grad_()
    init.requires_grad_()
    sparse.requires_grad_()
    refiner(features, init, sparse).square().mean().backward()
    for name, p in refiner.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name
    for t in (features, init, sparse):
        assert torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0
    assert bool((sparse.grad[sparse.detach() == 0] == 0).all())  # only the anchors' values matter


def test_gradcheck_one_step_float64():
    torch.manual_seed(0)
    refiner = _randomise(HyperbolicAffinityRefiner(3, kernel_sizes=(3, 5), iterations=1, embed_dim=2)).double()
    features, init, sparse = _inputs(b=1, c=3, h=4, w=5, dtype=torch.float64)
    features.requires_grad_()
    init.requires_grad_()
    anchors = sparse.clone()
    assert torch.autograd.gradcheck(lambda f, d: refiner(f, d, anchors), (features, init))
    # with respect to the parameters and the anchor values
    names = [n for n, _ in refiner.named_parameters()]
    params = tuple(p.detach().clone().requires_grad_() for p in refiner.parameters())
    values = sparse[sparse > 0].clone().requires_grad_()
    mask = sparse > 0

    def run(vals, *ps):
        s = torch.zeros_like(sparse).masked_scatter(mask, vals)
        return torch.func.functional_call(refiner, dict(zip(names, ps, strict=True)), (features.detach(), init, s))

    assert torch.autograd.gradcheck(run, (values, *params))


def test_float64_and_float32_agree_and_dtypes():
    # embeddings well inside the ball: at its edge the two dtypes keep different margins (BALL_EPS)
    refiner = _randomise(HyperbolicAffinityRefiner(6), scale=0.1)
    features, init, sparse = _inputs()
    out32 = refiner(features, init, sparse)
    out64 = refiner.double()(features.double(), init.double(), sparse.double())
    assert out32.dtype == torch.float32 and out64.dtype == torch.float64
    torch.testing.assert_close(out32.double(), out64, rtol=1e-5, atol=1e-5)


def test_autocast_keeps_the_propagation_in_float32():
    refiner = _randomise(HyperbolicAffinityRefiner(6))
    features, init, sparse = _inputs()
    ref = refiner(features, init, sparse)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out, extras = refiner(features, init, sparse, return_extras=True)
    assert out.dtype == torch.float32 and extras.affinity.dtype == torch.float32
    torch.testing.assert_close(extras.affinity.sum(1), torch.ones(2, 9, 11), rtol=1e-6, atol=1e-6)
    assert float((out - ref).detach().abs().max()) < 0.2  # the 1x1 convolutions ran in bfloat16


def test_bad_arguments_raise_clear_errors():
    with pytest.raises(ValueError, match="odd positive integers"):
        HyperbolicAffinityRefiner(6, kernel_sizes=(3, 4))
    with pytest.raises(ValueError, match="odd positive integers"):
        HyperbolicAffinityRefiner(6, kernel_sizes=(0,))
    with pytest.raises(ValueError, match="odd positive integers"):
        HyperbolicAffinityRefiner(6, kernel_sizes=(-3, 5))
    with pytest.raises(ValueError, match="non-empty sequence"):
        HyperbolicAffinityRefiner(6, kernel_sizes=())
    with pytest.raises(ValueError, match="must not repeat"):
        HyperbolicAffinityRefiner(6, kernel_sizes=(3, 3))
    with pytest.raises(ValueError, match="d_max must be a positive finite number"):
        HyperbolicAffinityRefiner(6, d_max=0)
    with pytest.raises(ValueError, match="d_max must be a positive finite number"):
        HyperbolicAffinityRefiner(6, d_max=-5.0)
    with pytest.raises(ValueError, match="iterations must be an integer >= 0"):
        HyperbolicAffinityRefiner(6, iterations=-1)
    with pytest.raises(ValueError, match="feature_channels must be a positive integer"):
        HyperbolicAffinityRefiner(0)
    with pytest.raises(ValueError, match="embed_dim must be a positive integer"):
        HyperbolicAffinityRefiner(6, embed_dim=0)
    with pytest.raises(ValueError, match="alpha_init must be a number in"):
        HyperbolicAffinityRefiner(6, alpha_init=1.0)
    refiner = HyperbolicAffinityRefiner(6)
    features, init, sparse = _inputs()
    with pytest.raises(ValueError, match=r"features must have shape \(B, 6, H, W\)"):
        refiner(features[:, :5], init, sparse)
    with pytest.raises(ValueError, match=r"init must have shape \(B, 1, H, W\)"):
        refiner(features, init[:, 0], sparse)
    with pytest.raises(ValueError, match="sparse must have the batch size and spatial size of features"):
        refiner(features, init, sparse[..., :-1])
    with pytest.raises(ValueError, match="init must have the batch size"):
        refiner(features, init[:1], sparse)
    with pytest.raises(TypeError, match="floating point"):
        refiner(features, init.long(), sparse)
    with pytest.raises(ValueError, match="iterations must be an integer >= 0"):
        refiner(features, init, sparse, iterations=-2)


# ------------------------------------------------------------------------------------- deployment
def _tiny():
    torch.manual_seed(0)
    refiner = _randomise(HyperbolicAffinityRefiner(5, kernel_sizes=(3, 5), iterations=2, embed_dim=3)).eval()
    return refiner, _inputs(b=1, c=5, h=10, w=13)


@pytest.mark.parametrize("grad", [True, False], ids=["graph", "no_grad"])
def test_torch_export_with_dynamic_size(grad):
    # without autograd the propagation refills a padded buffer in place: export must trace that too
    refiner, (features, init, sparse) = _tiny()
    h, w = torch.export.Dim("h", min=2, max=1024), torch.export.Dim("w", min=2, max=2048)
    spec = {2: h, 3: w}
    with torch.set_grad_enabled(grad):
        program = torch.export.export(refiner, (features, init, sparse), dynamic_shapes=(spec, spec, spec))
    for size in ((10, 13), (17, 6)):
        f, d, s = _inputs(b=1, c=5, h=size[0], w=size[1], seed=3)
        torch.testing.assert_close(program.module()(f, d, s), refiner(f, d, s))


def test_torch_compile_forward_and_backward():
    refiner, (features, init, sparse) = _tiny()
    compiled = torch.compile(refiner, backend="aot_eager", fullgraph=True)
    features.requires_grad_()
    out = compiled(features, init, sparse)
    torch.testing.assert_close(out, refiner(features, init, sparse))
    out.sum().backward()
    assert torch.isfinite(features.grad).all() and refiner.embed.weight.grad is not None


def test_torch_compile_inductor():
    refiner, (features, init, sparse) = _tiny()
    refiner = HyperbolicAffinityRefiner(5, kernel_sizes=(3,), iterations=2, embed_dim=3).eval()
    compiled = torch.compile(refiner, fullgraph=True)
    torch.testing.assert_close(compiled(features, init, sparse), refiner(features, init, sparse))


def test_torch_compile_without_autograd():
    refiner, (features, init, sparse) = _tiny()
    compiled = torch.compile(refiner, backend="aot_eager", fullgraph=True)
    with torch.no_grad():
        torch.testing.assert_close(compiled(features, init, sparse), refiner(features, init, sparse))


def test_onnx_export_matches(tmp_path):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxscript")
    refiner, (features, init, sparse) = _tiny()
    program = torch.onnx.export(refiner, (features, init, sparse), dynamo=True, verbose=False)
    path = tmp_path / "refiner.onnx"
    program.save(str(path))
    import onnx

    onnx.checker.check_model(str(path))
    ort = pytest.importorskip("onnxruntime")
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    names = [i.name for i in session.get_inputs()]
    (out,) = session.run(None, dict(zip(names, [features.numpy(), init.numpy(), sparse.numpy()], strict=True)))
    np.testing.assert_allclose(out, refiner(features, init, sparse).detach().numpy(), rtol=1e-5, atol=1e-5)
