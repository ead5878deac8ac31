"""``torch.compile`` with the Inductor backend: the Poisson prior in both paths, and the refiner at two sizes.

Every test here compiles, so they are kept small: tiny images, few solver iterations, one small refiner, static
shapes where dynamic ones only add compile time (the refiner test is the dynamic-shape one). Inductor's code
generation dominates their time; its vectorised C++ kernels are turned off here (``cpp.vec_isa_ok``), which halves
the compile time without changing what Dynamo and Inductor trace and lower. Inductor needs a C++ compiler.
"""

from __future__ import annotations

import shutil

import pytest
import torch

from oasis_modules import poisson_prior
from oasis_modules.refiner import HyperbolicAffinityRefiner

pytestmark = pytest.mark.skipif(
    not any(shutil.which(cxx) for cxx in ("g++", "c++", "clang++")), reason="Inductor needs a C++ compiler"
)

SIZES = [(24, 40), (25, 39)]  # two multigrid levels each; the second pads its odd sides on the way down
MAX_ITER = 3  # the compiled loop is unrolled: few iterations keep the graph small


@pytest.fixture(autouse=True)
def _fresh_compiler():
    torch._dynamo.reset()
    with torch._inductor.config.patch({"cpp.vec_isa_ok": False}):
        yield
    torch._dynamo.reset()


def _inputs(h: int, w: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """A batch of 2 with different anchor counts: 10 % of the pixels, and the lower half of that."""
    g = torch.Generator().manual_seed(seed)
    guide = 1 + torch.rand(2, 1, h, w, generator=g)
    sparse = torch.where(torch.rand(2, 1, h, w, generator=g) < 0.1, 2 + torch.rand(2, 1, h, w, generator=g), 0.0)
    sparse[1, :, : h // 2] = 0
    counts = (sparse > 0).flatten(1).sum(1).tolist()
    assert counts[0] != counts[1] and min(counts) > 0
    return guide, sparse


def _sync_free(guide: torch.Tensor, sparse: torch.Tensor):
    out, info = poisson_prior(guide, sparse, max_iter=MAX_ITER, sync_free=True, return_info=True)
    return out, info.iterations, info.converged


def test_sync_free_prior_compiles_whole_forward_and_backward():
    compiled = torch.compile(_sync_free, fullgraph=True, dynamic=False)  # no graph break allowed
    for h, w in SIZES[1:]:  # the odd size only: the same code as the even one, plus the padding (one compile)
        guide, sparse = _inputs(h, w)
        guide.requires_grad_()
        sparse.requires_grad_()
        weight = torch.randn(guide.shape, generator=torch.Generator().manual_seed(1))
        out, iterations, converged = compiled(guide, sparse)
        ref, ref_iterations, ref_converged = _sync_free(guide, sparse)
        scale = float((ref - guide).detach().abs().max())
        torch.testing.assert_close(out, ref, rtol=1e-6, atol=1e-6 * scale)
        assert iterations.tolist() == ref_iterations.tolist() == [MAX_ITER, MAX_ITER]
        assert converged.tolist() == ref_converged.tolist()
        got = torch.autograd.grad((out * weight).sum(), (guide, sparse))
        want = torch.autograd.grad((ref * weight).sum(), (guide, sparse))
        for a, b in zip(got, want, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5 * float(b.abs().max()))


def test_default_path_compiles_with_default_settings():
    # the host reads of the default path break the graph; its solve runs eagerly behind torch.compiler.disable
    def fn(guide, sparse):
        return poisson_prior(guide, sparse) * 2.0

    compiled = torch.compile(fn)
    for h, w in SIZES:
        guide, sparse = _inputs(h, w)
        guide.requires_grad_()
        out = compiled(guide, sparse)
        ref = fn(guide, sparse)
        torch.testing.assert_close(out, ref, rtol=1e-6, atol=1e-6)
        (got,) = torch.autograd.grad(out.sum(), guide)
        (want,) = torch.autograd.grad(ref.sum(), guide)
        torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-6)


def test_refiner_compiles_at_two_sizes():
    torch.manual_seed(0)
    refiner = HyperbolicAffinityRefiner(4, kernel_sizes=(3,), iterations=2, embed_dim=2, d_max=10.0)
    compiled = torch.compile(refiner, dynamic=True)  # one graph for both sizes: sizes derived from symbols
    with torch.no_grad():  # the inference path: one padded buffer refilled in place every step
        for h, w in ((16, 24), (21, 30)):
            features = torch.randn(2, 4, h, w)
            init = 2 + torch.rand(2, 1, h, w)
            sparse = torch.where(torch.rand(2, 1, h, w) < 0.2, 3 + torch.rand(2, 1, h, w), 0.0)
            torch.testing.assert_close(compiled(features, init, sparse), refiner(features, init, sparse))


def _tiny_model(sync_free: bool):
    """The real architecture at the smallest widths: what is traced is the same, the graph is small."""
    from oasis_modules import OASISDC, PoissonPrior, ResidualHead

    torch.manual_seed(0)
    head = ResidualHead(3, features=(4, 8), d_max=10.0)
    refiner = HyperbolicAffinityRefiner(head.out_channels, (3,), iterations=1, embed_dim=2, d_max=10.0)
    model = OASISDC(PoissonPrior(d_max=10.0, max_iter=MAX_ITER if sync_free else None), head, refiner)
    model.sync_free = sync_free
    with torch.no_grad():  # random weights everywhere: the fresh residual layer is zero
        for p in model.parameters():
            if p.dim() > 1:
                p.normal_(0, 0.1)
    return model


def _model_inputs(h: int, w: int):
    guide, sparse = _inputs(h, w)
    g = torch.Generator().manual_seed(h)
    return torch.rand(2, 3, h, w, generator=g), sparse, (1.0 / guide).requires_grad_()


def _step(model, image, sparse, relative):
    """Forward and backward of a training step: the parameters' and the relative map's gradients."""
    from oasis_modules import DepthCompletionLoss

    model.zero_grad()
    relative.grad = None
    out = model(image, sparse, relative)
    DepthCompletionLoss(d_max=10.0)(out.depth, sparse).backward()
    return out.depth.detach(), [relative.grad.clone()] + [p.grad.clone() for p in model.parameters()]


def test_whole_model_compiles_fullgraph_and_trains_through_it():
    model = _tiny_model(sync_free=True)
    compiled = torch.compile(model, fullgraph=True, dynamic=False)  # one graph, no break anywhere
    # odd sides: the prior's multigrid pads them on the way down, the head pads its input and crops its outputs
    # (even sizes run the same code without the padding; a second size would double this test's compile time)
    inputs = _model_inputs(17, 23)
    out, grads = _step(compiled, *inputs)
    ref, ref_grads = _step(model, *inputs)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
    scale = max(float(b.abs().max()) for b in ref_grads)
    for a, b in zip(grads, ref_grads, strict=True):  # the prior's adjoint solve included (relative's gradient)
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5 * scale)
    # inference is not compiled again here (a third graph, a third of this test's time): its only code that differs
    # from this forward, the refiner's in-place buffers under no_grad, is test_refiner_compiles_at_two_sizes's, and
    # tests/test_runner.py traces FrameRunner(mode="compile") over the whole model (with the aot_eager backend)


def test_user_network_with_the_default_prior_compiles_with_default_settings():
    from oasis_modules import PoissonPrior

    class Net(torch.nn.Module):  # a user's network: a convolution in front of the default (host-reading) prior
        def __init__(self):
            super().__init__()
            self.conv = torch.nn.Conv2d(1, 1, 3, padding=1)
            self.prior = PoissonPrior(d_max=10.0, robust=False)  # the robust fit: compile time, not coverage

        def forward(self, relative, sparse):
            return self.prior(torch.nn.functional.softplus(self.conv(relative)) + 0.1, sparse) * 2.0

    torch.manual_seed(0)
    net = Net().double()  # float64: the robust fit's gradient amplifies float32 rounding differences
    compiled = torch.compile(net)
    for h, w in SIZES[1:]:  # one size: a second one (a recompile) is test_default_path_compiles_with_default_settings's
        _, sparse, relative = _model_inputs(h, w)
        relative, sparse = relative.detach().double(), sparse.double()
        out = compiled(relative, sparse)
        ref = net(relative, sparse)
        torch.testing.assert_close(out, ref, rtol=1e-9, atol=1e-9)
        (got,) = torch.autograd.grad(out.sum(), net.conv.weight)
        (want,) = torch.autograd.grad(ref.sum(), net.conv.weight)
        torch.testing.assert_close(got, want, rtol=1e-7, atol=1e-9)
