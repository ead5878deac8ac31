import dataclasses

import pytest
import torch
from _host_reads import HOST_READS, OpNames
from _scenes import lidar_rows, smooth_depth

from oasis_modules.losses import DepthCompletionLoss
from oasis_modules.oasisdc import OASISDC, OASISDCOutput
from oasis_modules.poisson import poisson_prior
from oasis_modules.prior import PoissonPrior
from oasis_modules.refiner import HyperbolicAffinityRefiner
from oasis_modules.residual_head import ResidualHead


def _scene(b=2, h=40, w=56, seed=0):
    depth = torch.cat([smooth_depth(h, w, seed + i, torch.float32) for i in range(b)])
    mask = torch.cat([lidar_rows(h, w, lines=14, seed=seed + i) for i in range(b)])
    sparse = torch.where(mask, depth, torch.zeros_like(depth))
    relative = 2.5 / depth + 0.1 + 0.002 * torch.randn(b, 1, h, w, generator=torch.Generator().manual_seed(seed))
    image = (depth / depth.amax()).expand(b, 3, h, w).contiguous()
    return image, sparse, relative, depth


def _n_params(module):
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def _expected_params(image_channels=3, features=(16, 32, 48, 64), kernels=3, embed=8):
    """The parameter count of the documented architecture (docs/model.md), written out layer by layer."""

    def conv(cin, cout, k=3):
        return k * k * cin * cout + cout

    def norm(c):  # group normalisation: a scale and a shift per channel
        return 2 * c

    n = 0
    cin = image_channels + 3  # X = [I, P, E, M_L]
    for c in features:  # encoder: two 3x3 convolutions per level, each normalised
        n += conv(cin, c) + norm(c) + conv(c, c) + norm(c)
        cin = c
    for level in range(len(features) - 2, -1, -1):  # decoder: upsampled + skip + E -> c_l, normalised
        n += conv(features[level + 1] + features[level] + 1, features[level]) + norm(features[level])
    n += conv(features[0], 1)  # the residual layer
    c0 = features[0]
    n += conv(c0, embed, 1) + conv(c0, kernels) + conv(c0, 1, 1) + 1 + kernels  # W_f, gates, W_alpha, c, tau_k
    return n


def test_default_configuration_matches_the_documented_architecture_and_the_papers_budget():
    model = OASISDC()
    assert _n_params(model.prior) == 0  # the prior is training-free
    assert _n_params(model) == _expected_params()
    # the paper gives 0.219 M learnable parameters and no widths: ours are chosen to stay within 15 % of it
    assert abs(_n_params(model) - 219_000) / 219_000 < 0.15
    assert _n_params(
        OASISDC(head=ResidualHead(1, (8, 16), d_max=80.0), refiner=HyperbolicAffinityRefiner(8, (3, 5)))
    ) == (_expected_params(1, (8, 16), kernels=2))


def test_outputs():
    image, sparse, relative, _ = _scene()
    out = OASISDC(d_max=40.0)(image, sparse, relative)
    assert isinstance(out, OASISDCOutput)
    names = {f.name for f in dataclasses.fields(out)}
    assert names == {"depth", "init", "prior", "residual", "alpha", "gates", "guide"}
    for name in names - {"gates"}:
        assert getattr(out, name).shape == (2, 1, 40, 56), name
    assert out.gates.shape == (2, 3, 40, 56)
    assert float(out.depth.min()) >= 0 and float(out.depth.max()) <= 40.0
    torch.testing.assert_close(out.gates.sum(1), torch.ones(2, 40, 56))


def test_untrained_model_reproduces_the_prior_and_the_lidar_exactly():
    # zero last layer (the default), alpha = 1 at the LiDAR pixels, T = 0
    image, sparse, relative, _ = _scene()
    model = OASISDC(refiner=HyperbolicAffinityRefiner(16, iterations=0))
    with torch.no_grad():
        model.refiner.alpha.bias.fill_(100.0)
    out = model(image, sparse, relative)
    lidar = sparse > 0
    assert torch.equal(out.prior, PoissonPrior(d_max=80.0)(relative, sparse))
    assert torch.equal(out.init, out.prior) and torch.equal(out.depth, out.prior)
    assert torch.equal(out.depth[lidar], sparse[lidar])
    assert bool((out.alpha == 1).all()) and torch.equal(out.residual, torch.zeros_like(out.residual))
    # with propagation, the LiDAR pixels are still the measurements exactly
    model.refiner.iterations = 6
    out6 = model(image, sparse, relative)
    assert torch.equal(out6.depth[lidar], sparse[lidar])
    assert torch.equal(out6.init, out.prior)


def test_zero_iterations_return_init():
    image, sparse, relative, _ = _scene()
    model = OASISDC(refiner=HyperbolicAffinityRefiner(16, iterations=0))
    with torch.no_grad():
        model.head.residual.weight.normal_(0, 0.01)
    out = model(image, sparse, relative)
    assert out.residual.abs().max() > 0
    assert torch.equal(out.depth, out.init)
    torch.testing.assert_close(out.init, (out.prior + out.residual).clamp(0, 80.0))


def test_use_residual_off():
    image, sparse, relative, _ = _scene()
    model = OASISDC(use_residual=False)
    with torch.no_grad():
        model.head.residual.weight.normal_(0, 0.01)  # would change D0 if it were used
    out = model(image, sparse, relative)
    assert torch.equal(out.init, out.prior.clamp(0, 80.0))
    assert torch.equal(out.residual, torch.zeros_like(out.residual))
    out.depth.mean().backward()
    assert model.head.residual.weight.grad is None  # unused
    assert model.head.encoder[0][0].weight.grad.abs().sum() > 0  # the features still guide the refiner


def test_use_scale_off_uses_the_relative_map_directly():
    image, sparse, _, depth = _scene()
    guide = depth * 1.3 + 0.5  # a depth-like map with the wrong scale and shift
    model = OASISDC(use_scale=False, d_max=80.0)
    out = model(image, sparse, guide)
    assert torch.equal(out.guide, guide.clamp(1e-3, 80.0))
    assert torch.equal(out.prior, poisson_prior(out.guide, sparse))
    lidar = sparse > 0
    assert torch.equal(out.prior[lidar], sparse[lidar])
    # with the alignment on, the same input is first fitted to the anchors (here in depth space)
    aligned = OASISDC(prior=PoissonPrior(space="depth", d_max=80.0), use_scale=True)(image, sparse, guide)
    torch.testing.assert_close(aligned.guide, depth, rtol=1e-4, atol=1e-4)
    assert (out.guide - depth).abs().max() > 1.0


def test_gradients_reach_every_parameter():
    image, sparse, relative, depth = _scene()
    model = OASISDC()
    with torch.no_grad():  # past the zero initialisation, every layer is on the gradient path
        model.head.residual.weight.normal_(0, 0.01)
    out = model(image, sparse, relative)
    DepthCompletionLoss()(out.depth, depth).backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name


def test_gradients_reach_the_relative_map_through_the_prior():
    image, sparse, relative, _ = _scene(b=1, h=16, w=20)
    relative = relative.double().requires_grad_()
    model = OASISDC(d_max=80.0).double()
    model(image.double(), sparse.double(), relative).depth.sum().backward()
    assert torch.isfinite(relative.grad).all() and relative.grad.abs().sum() > 0


def test_a_few_steps_of_training_lower_the_loss():
    torch.manual_seed(0)
    image, sparse, relative, depth = _scene(b=2, h=24, w=40)
    model = OASISDC(d_max=40.0)
    with torch.no_grad():
        prior, guide = model.compute_prior(sparse, relative)
    loss_fn = DepthCompletionLoss(w_l1l2=1.0, w_silog=1.0)
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(12):
        loss = loss_fn(model.refine_prior(image, sparse, prior, guide).depth, depth)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    assert max(losses) <= losses[0] * 1.01  # no blow-up in the first steps (the residual gain)
    assert losses[-1] < 0.5 * losses[0]


def test_d_max_is_shared_and_checked():
    model = OASISDC(d_max=10.0)
    assert model.prior.d_max == model.head.d_max == model.refiner.d_max == 10.0
    assert OASISDC(head=ResidualHead(d_max=10.0), refiner=HyperbolicAffinityRefiner(16, d_max=10.0)).d_max == 10.0
    with pytest.raises(ValueError, match=r"head.d_max \(80.0\) must equal the model's d_max \(10.0\)"):
        OASISDC(head=ResidualHead(d_max=80.0), d_max=10.0)
    with pytest.raises(ValueError, match=r"refiner.d_max \(80.0\) must equal"):
        OASISDC(head=ResidualHead(d_max=10.0), refiner=HyperbolicAffinityRefiner(16))
    with pytest.raises(ValueError, match=r"prior.d_max \(80.0\) must equal"):
        OASISDC(prior=PoissonPrior(d_max=80.0), d_max=10.0)
    assert OASISDC(prior=PoissonPrior(d_max=None), d_max=10.0).prior.d_max is None
    with pytest.raises(ValueError, match="d_max must be a finite number above 0.001, got 0.0"):
        OASISDC(d_max=0.0)
    with pytest.raises(ValueError, match="d_max must be a finite number above 0.001, got -10.0"):
        OASISDC(d_max=-10.0)


def test_bad_configuration_and_inputs():
    with pytest.raises(ValueError, match=r"refiner.feature_channels \(8\) must equal the head's feature channels"):
        OASISDC(refiner=HyperbolicAffinityRefiner(8))
    with pytest.raises(TypeError, match="head must be a ResidualHead"):
        OASISDC(head=torch.nn.Identity())
    model = OASISDC()
    image, sparse, relative, _ = _scene()
    with pytest.raises(ValueError, match=r"image must have shape \(B, 3, H, W\)"):
        model(image[:, :1], sparse, relative)
    with pytest.raises(ValueError, match="relative must have the batch size and spatial size of image"):
        model(image, sparse, relative[..., :-2])
    with pytest.raises(ValueError, match="sparse must have the batch size"):
        model(image, sparse[:1], relative)
    with pytest.raises(ValueError, match=r"sparse must have shape \(B, 1, H, W\)"):
        model(image, sparse[:, 0], relative)
    with pytest.raises(ValueError, match="at least 2 anchors"):
        model(image, torch.zeros_like(sparse), relative)


def test_the_learnable_part_exports():
    torch.manual_seed(0)
    image, sparse, relative, _ = _scene(b=1, h=16, w=24)
    model = OASISDC(refiner=HyperbolicAffinityRefiner(16, kernel_sizes=(3, 5), iterations=2), d_max=80.0).eval()
    with torch.no_grad():
        model.head.residual.weight.normal_(0, 0.01)
        prior, guide = model.compute_prior(sparse, relative)

    class Learnable(torch.nn.Module):
        def __init__(self, m):
            super().__init__()
            self.m = m

        def forward(self, image, sparse, prior, guide):
            return self.m.refine_prior(image, sparse, prior, guide).depth

    wrapper = Learnable(model)
    program = torch.export.export(wrapper, (image, sparse, prior, guide))
    torch.testing.assert_close(program.module()(image, sparse, prior, guide), model(image, sparse, relative).depth)
    compiled = torch.compile(model.refine_prior, backend="aot_eager", fullgraph=True)
    out = compiled(image, sparse, prior, guide)
    assert isinstance(out, OASISDCOutput)
    torch.testing.assert_close(out.depth, model(image, sparse, relative).depth)


def test_autocast_end_to_end():
    image, sparse, relative, depth = _scene(b=1, h=24, w=32)
    model = OASISDC()
    with torch.no_grad():
        model.head.residual.weight.normal_(0, 0.01)
    ref = model(image, sparse, relative)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(image, sparse, relative)
        loss = DepthCompletionLoss()(out.depth, depth)
    loss.backward()
    assert out.depth.dtype == torch.float32 and torch.isfinite(out.depth).all()
    assert float((out.depth - ref.depth).detach().abs().max()) < 1.0
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


# ------------------------------------------------------------------------------------------- sync-free path
def _trained_looking(model):
    """Random weights in every layer (a fresh head's residual layer is zero, which would hide a path)."""
    torch.manual_seed(0)
    with torch.no_grad():
        for p in model.parameters():
            if p.dim() > 1:
                p.normal_(0, 0.1)
    return model


def _uneven_scene(h, w):
    image, sparse, relative, depth = _scene(b=2, h=h, w=w)
    sparse[1, :, : h // 2] = 0  # different anchor counts per sample
    counts = (sparse > 0).flatten(1).sum(1).tolist()
    assert counts[0] != counts[1] and min(counts) >= 2
    return image, sparse, relative, depth


def test_sync_free_switch():
    model = OASISDC(d_max=10.0)
    assert not model.sync_free and "sync_free=False" in repr(model)
    model.sync_free = True
    assert model.prior.sync_free and "sync_free=True" in repr(model.prior)
    prior = PoissonPrior(d_max=10.0)
    assert OASISDC(prior, d_max=10.0, sync_free=True).sync_free and prior.sync_free
    assert not OASISDC(PoissonPrior(d_max=10.0, sync_free=True), d_max=10.0, sync_free=False).sync_free


@pytest.mark.parametrize(("h", "w"), [(24, 40), (33, 47)])
def test_sync_free_forward_and_backward_read_nothing_on_the_host(h, w, monkeypatch):
    from oasis_modules import _policy

    image, sparse, relative, depth = _uneven_scene(h, w)
    model = _trained_looking(OASISDC(d_max=80.0))
    relative.requires_grad_()

    def step():
        out = model(image, sparse, relative)
        DepthCompletionLoss()(out.depth, depth).backward()
        return out.depth.detach()

    with OpNames() as default:
        want = step()
    assert default.ops & HOST_READS  # the recorder sees the default path's host reads
    model.sync_free = True
    # as while torch.compile traces or a CUDA graph is captured: the one-read value checks are skipped too
    monkeypatch.setattr(_policy, "host_reads_allowed", lambda device: False)
    with OpNames() as free:
        got = step()
    assert not free.ops & HOST_READS
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)


def test_sync_free_gradients_equal_the_default_path():
    image, sparse, relative, depth = _uneven_scene(24, 32)
    model = _trained_looking(OASISDC(d_max=80.0)).double()
    grads = []
    for sync_free in (False, True):
        model.sync_free = sync_free
        model.zero_grad()
        rel = relative.double().requires_grad_()
        out = model(image.double(), sparse.double(), rel)
        DepthCompletionLoss()(out.depth, depth.double()).backward()
        grads.append([rel.grad] + [p.grad for p in model.parameters()])
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(b, a, rtol=1e-6, atol=1e-9 * float(a.abs().max()))


# ------------------------------------------------------------------------------------------- mixed precision
@pytest.mark.parametrize("amp_dtype", [torch.bfloat16, torch.float16])
def test_amp_runs_head_and_refiner_in_low_precision_and_the_prior_in_float32(amp_dtype):
    image, sparse, relative, depth = _scene(b=2, h=24, w=40)
    model = _trained_looking(OASISDC(d_max=80.0))
    ref = model(image, sparse, relative)
    model.amp_dtype = amp_dtype
    out = model(image, sparse, relative)
    assert torch.equal(out.prior, ref.prior) and torch.equal(out.guide, ref.guide)  # the solve: float32, unchanged
    assert all(getattr(out, f).dtype == torch.float32 for f in ("depth", "init", "residual", "alpha", "gates"))
    assert not torch.equal(out.depth, ref.depth)  # the head did run in low precision
    torch.testing.assert_close(out.depth, ref.depth, rtol=0, atol=0.05 * 80.0)
    DepthCompletionLoss()(out.depth, depth).backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    # the caller's own autocast does not reach the prior either
    model.amp_dtype = None
    with torch.autocast("cpu", dtype=amp_dtype):
        wrapped = model(image, sparse, relative)
    assert torch.equal(wrapped.prior, ref.prior)
    assert "amp_dtype=torch." in repr(OASISDC(amp_dtype=amp_dtype))


def test_amp_dtype_is_checked():
    with pytest.raises(ValueError, match=r"amp_dtype must be one of \(None, torch.bfloat16, torch.float16\)"):
        OASISDC(amp_dtype=torch.float64)


_TYPE_CHECKS = ("tensor_4d", "check_depth_map", "mask_4d", "check_mask")
"""The package's checks of one tensor argument's type and shape (``oasis_modules._checks``)."""

_PAIR_CHECKS = ("same_grid", "check_same_shape_device")
"""The package's checks that two tensor arguments share a grid."""


def _count_checks(monkeypatch, inputs: dict[str, torch.Tensor]) -> dict:
    """Patch every binding of the checks and of the anchor rule in the package; count the calls on ``inputs``.

    The counts: the type-and-shape checks of each input (by identity), the grid checks of each pair of inputs, and
    the calls of the anchor rule.
    """
    import sys

    from oasis_modules import _anchor_rule, _checks

    counts: dict = {name: 0 for name in inputs} | {"pairs": {}, "anchor rule": 0}
    depth = [0]  # a check that calls another counts once

    def names(args) -> list[str]:
        return [name for arg in args[:2] for name, x in inputs.items() if arg is x]

    def counting(original, kind):
        def wrapper(*args, **kwargs):
            if kind == "rule":
                counts["anchor rule"] += 1
            elif depth[0] == 0 and kind == "type":
                for name in names(args[:1]):
                    counts[name] += 1
            elif depth[0] == 0 and len(pair := tuple(sorted(names(args)))) == 2:
                counts["pairs"][pair] = counts["pairs"].get(pair, 0) + 1
            depth[0] += kind != "rule"
            try:
                return original(*args, **kwargs)
            finally:
                depth[0] -= kind != "rule"

        return wrapper

    wrapped = {getattr(_checks, n): counting(getattr(_checks, n), "type") for n in _TYPE_CHECKS}
    wrapped |= {getattr(_checks, n): counting(getattr(_checks, n), "pair") for n in _PAIR_CHECKS}
    wrapped[_anchor_rule.valid_anchors] = counting(_anchor_rule.valid_anchors, "rule")
    for module in [m for name, m in sys.modules.items() if name.startswith("oasis_modules") and m is not None]:
        for attr, value in list(vars(module).items()):
            if callable(value) and value in wrapped:
                monkeypatch.setattr(module, attr, wrapped[value])
    return counts


@pytest.mark.parametrize("filtered", [False, True], ids=["no filter", "anchor filter"])
@pytest.mark.parametrize("sync_free", [False, True], ids=["default", "sync_free"])
def test_forward_checks_each_input_once_and_applies_the_anchor_rule_once(monkeypatch, filtered, sync_free):
    from oasis_modules import TrustedAnchors

    image, sparse, relative, _ = _scene(b=1)
    model = OASISDC(d_max=80.0, sync_free=sync_free, anchor_filter=TrustedAnchors() if filtered else None)
    counts = _count_checks(monkeypatch, {"image": image, "sparse": sparse, "relative": relative})
    model(image, sparse, relative)
    assert counts["image"] == counts["sparse"] == counts["relative"] == 1
    assert set(counts["pairs"].values()) <= {1}, counts["pairs"]
    assert counts["anchor rule"] == 1


def test_the_check_counter_sees_the_checks_of_a_public_function(monkeypatch):
    _, sparse, relative, _ = _scene(b=1)
    guide = relative.clamp_min(0.1)
    counts = _count_checks(monkeypatch, {"sparse": sparse, "guide": guide})
    poisson_prior(guide, sparse)  # a public function checks its inputs itself
    assert counts["sparse"] == counts["guide"] == 1
    assert counts["pairs"] == {("guide", "sparse"): 1}
    assert counts["anchor rule"] == 1
