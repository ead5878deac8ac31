"""``FrameRunner``: eager and compiled on the CPU; CUDA-graph replay where a GPU is present."""

import pytest
import torch
from _scenes import lidar_rows, smooth_depth

from oasis_modules import OASISDC, HyperbolicAffinityRefiner, PoissonPrior, ResidualHead
from oasis_modules.runner import FrameRunner

CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs need a GPU")


def _model(sync_free=False, max_iter=None):
    torch.manual_seed(0)
    head = ResidualHead(3, features=(4, 8), d_max=80.0)
    refiner = HyperbolicAffinityRefiner(head.out_channels, (3, 5), iterations=2, embed_dim=2, d_max=80.0)
    model = OASISDC(PoissonPrior(d_max=80.0, max_iter=max_iter), head, refiner, sync_free=sync_free)
    with torch.no_grad():
        for p in model.parameters():
            if p.dim() > 1:
                p.normal_(0, 0.1)
    return model


def _frame(h=24, w=40, b=2, device="cpu"):
    depth = torch.cat([smooth_depth(h, w, i, torch.float32) for i in range(b)])
    mask = torch.cat([lidar_rows(h, w, lines=8, seed=i) for i in range(b)])
    sparse = torch.where(mask, depth, 0.0)
    sparse[-1, :, : h // 2] = 0  # different anchor counts
    image = (depth / depth.amax()).expand(b, 3, h, w).contiguous()
    return [t.to(device) for t in (image, sparse, 2.5 / depth + 0.1)]


def test_eager_mode_is_the_sync_free_model():
    model = _model()
    runner = FrameRunner(model)
    assert model.sync_free and not model.training and runner.mode_for(torch.device("cpu")) == "eager"
    frame = _frame()
    out = runner(*frame)
    with torch.no_grad():
        want = _model(sync_free=True).eval()(*frame)
    torch.testing.assert_close(out.depth, want.depth, rtol=0, atol=0)
    assert not out.depth.requires_grad
    assert repr(runner).startswith("FrameRunner(mode='auto', check_inputs=True")


def test_compile_mode_equals_eager():
    model = _model(max_iter=3)  # the solver's loop is unrolled when traced: 3 iterations trace what 20 do
    runner = FrameRunner(model, "compile", compile_options={"backend": "aot_eager"})
    for h, w in ((25, 37),):  # one size: the whole-model Inductor compile is tests/test_compile.py's
        frame = _frame(h, w)
        out = runner(*frame)
        with torch.no_grad():
            torch.testing.assert_close(out.depth, model(*frame).depth, rtol=1e-5, atol=1e-5)
    # compiled and unchecked, no check can run: a bad value comes out as NaN, never as a plausible number
    runner.check_inputs = False
    image, sparse, relative = frame
    relative = relative.clone()
    relative[1, 0, 0, 0] = float("nan")
    out = runner(image, sparse, relative)
    assert torch.isnan(out.depth[1]).any() and torch.isfinite(out.depth[0]).all()


def test_bad_frames_get_the_default_paths_errors():
    runner = FrameRunner(_model())
    image, sparse, relative = _frame()
    bad = image.clone()
    bad[0, 1, 2, 3] = float("nan")
    with pytest.raises(ValueError, match="image must be finite everywhere, but it holds 1 NaN"):
        runner(bad, sparse, relative)
    bad = relative.clone()
    bad[1, 0, 0, 0] = float("inf")
    with pytest.raises(ValueError, match="relative must be finite everywhere"):
        runner(image, sparse, bad)
    few = sparse.clone()
    few[1] = 0
    with pytest.raises(ValueError, match=r"at least 2 anchors per sample; sample\(s\) \[1\] have \[0\]"):
        runner(image, few, relative)
    with pytest.raises(ValueError, match=r"relative must have shape \(B, 1, H, W\)"):
        runner(image, sparse, relative[:, 0])
    # eager and unchecked, the library's own checks still run: a host read is allowed outside a capture
    with pytest.raises(ValueError, match="relative must be finite everywhere"):
        FrameRunner(_model(), check_inputs=False)(image, sparse, bad)


def test_bad_configuration():
    with pytest.raises(ValueError, match="mode must be one of"):
        FrameRunner(_model(), "graph")
    with pytest.raises(TypeError, match="model must be an OASISDC, got Conv2d"):
        FrameRunner(torch.nn.Conv2d(1, 1, 1))
    with pytest.raises(ValueError, match="mode='cuda-graph' needs CUDA inputs, got inputs on cpu"):
        FrameRunner(_model(), "cuda-graph")(*_frame())


@CUDA
def test_cuda_graph_replay_equals_eager():
    model = _model().cuda()
    runner = FrameRunner(model, "cuda-graph", max_graphs=1)
    for h, w in ((24, 40), (25, 37), (24, 40)):  # a new size captures a new graph; max_graphs=1 drops the old one
        frame = _frame(h, w, device="cuda")
        first = runner(*frame)
        again = runner(*[t.flip(-1).contiguous() for t in frame])  # new values, the same graph
        with torch.no_grad():
            torch.testing.assert_close(first.depth, model(*frame).depth, rtol=1e-5, atol=1e-5)
            flipped = model(*[t.flip(-1).contiguous() for t in frame]).depth
        torch.testing.assert_close(again.depth, flipped, rtol=1e-5, atol=1e-5)
        assert len(runner._graphs) == 1
