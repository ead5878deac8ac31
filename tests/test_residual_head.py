import numpy as np
import pytest
import torch

from oasis_modules.residual_head import ResidualHead


def _inputs(b=2, h=21, w=34, d_max=80.0, seed=0, dtype=torch.float32, channels=3):
    g = torch.Generator().manual_seed(seed)
    image = torch.rand(b, channels, h, w, generator=g, dtype=dtype)
    prior = 1.0 + (d_max - 2.0) * torch.rand(b, 1, h, w, generator=g, dtype=dtype)
    relative = prior * (1 + 0.1 * torch.randn(b, 1, h, w, generator=g, dtype=dtype))
    mask = torch.rand(b, 1, h, w, generator=g) < 0.1
    return image, prior, relative, mask


def _randomise_last_layer(head, seed=1):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        head.residual.weight.copy_(0.01 * torch.randn(head.residual.weight.shape, generator=g))
        head.residual.bias.fill_(0.001)
    return head


@pytest.mark.parametrize("size", [(1, 1), (5, 7), (21, 34), (32, 64), (33, 65)])
def test_untrained_head_returns_the_prior_exactly_at_any_size(size):
    head = ResidualHead(d_max=80.0)
    image, prior, relative, mask = _inputs(h=size[0], w=size[1])
    init, features, residual = head(image, prior, relative, mask, return_residual=True)
    assert torch.equal(init, prior)
    assert torch.equal(residual, torch.zeros_like(prior))
    assert features.shape == (2, head.out_channels, *size) and torch.isfinite(features).all()


def test_untrained_head_clamps_the_prior_to_the_depth_range():
    head = ResidualHead(d_max=10.0)
    image, prior, relative, mask = _inputs(d_max=10.0)
    prior = prior.clone()
    prior[0, 0, 0, 0], prior[0, 0, 0, 1] = -1.0, 12.0
    init, _ = head(image, prior, relative, mask)
    assert init[0, 0, 0, 0] == 0.0 and init[0, 0, 0, 1] == 10.0
    inside = (prior >= 0) & (prior <= 10)
    assert torch.equal(init[inside], prior[inside])


def test_trained_head_output_is_prior_plus_residual_clamped():
    head = _randomise_last_layer(ResidualHead(d_max=80.0))
    image, prior, relative, mask = _inputs()
    init, _, residual = head(image, prior, relative, mask, return_residual=True)
    assert residual.abs().max() > 0
    torch.testing.assert_close(init, (prior + residual).clamp(0, 80.0))
    # R = residual_gain * d_max * tanh(r(F))
    double = ResidualHead(d_max=80.0, residual_gain=0.2)
    double.load_state_dict(head.state_dict())
    torch.testing.assert_close(double(image, prior, relative, mask, return_residual=True)[2], 2 * residual)
    decoder_view = ResidualHead(d_max=80.0, guidance="decoder")  # the same weights, F = the decoder's output
    decoder_view.load_state_dict(head.state_dict())
    decoded = decoder_view.encode(image, prior, relative, mask)
    torch.testing.assert_close(residual, 0.1 * 80.0 * torch.tanh(head.residual(decoded)))


def test_the_refiners_features_are_the_encoders_full_resolution_output():
    # the paper: "Let F denote encoder features at the image resolution"; R = f_dec(F) comes out of the decoder
    head = _randomise_last_layer(ResidualHead(features=(8, 12, 16), d_max=80.0))
    seen = {}
    head.encoder[0].register_forward_hook(lambda m, i, o: seen.__setitem__("encoder", o))
    head.decoder[-1].register_forward_hook(lambda m, i, o: seen.__setitem__("decoder", o))
    image, prior, relative, mask = _inputs()  # an odd size: padded inside, cropped back
    h, w = image.shape[-2:]
    _, feats, residual = head(image, prior, relative, mask, return_residual=True)
    assert torch.equal(feats, seen["encoder"][..., :h, :w])
    torch.testing.assert_close(residual, 0.1 * 80.0 * torch.tanh(head.residual(seen["decoder"][..., :h, :w])))
    assert torch.equal(head.encode(image, prior, relative, mask), feats)
    other = ResidualHead(features=(8, 12, 16), d_max=80.0, guidance="decoder")
    other.load_state_dict(head.state_dict())  # our variant: the same weights, the decoder's output as F
    _, feats_dec, residual_dec = other(image, prior, relative, mask, return_residual=True)
    assert torch.equal(feats_dec, seen["decoder"][..., :h, :w]) and torch.equal(residual_dec, residual)
    assert "guidance='encoder'" in repr(head) and "guidance='decoder'" in repr(other)
    with pytest.raises(ValueError, match=r"guidance must be one of \('encoder', 'decoder'\), got 'skip'"):
        ResidualHead(guidance="skip")


def test_the_residual_is_bounded_whatever_the_weights():
    # an optimiser step that blows the last layer up cannot push D0 out of P +- g d_max (where the clamp would
    # cut the gradient for good)
    head = ResidualHead(d_max=80.0)
    with torch.no_grad():
        head.residual.weight.normal_(0.0, 1e6)
    image, prior, relative, mask = _inputs()
    _, _, residual = head(image, prior, relative, mask, return_residual=True)
    assert residual.abs().max() <= 0.1 * 80.0 and torch.isfinite(residual).all()
    head.residual.weight.grad = None


def test_the_monocular_map_and_the_mask_reach_the_features():
    head = ResidualHead(features=(8, 12, 16), d_max=80.0)
    image, prior, relative, mask = _inputs()
    _, f0 = head(image, prior, relative, mask)
    _, f1 = head(image, prior, relative * 1.5, mask)
    _, f2 = head(image, prior, relative, ~mask)
    assert (f0 - f1).abs().max() > 1e-4 and (f0 - f2).abs().max() > 1e-4
    # a float 0/1 mask is the same as a bool mask
    _, f3 = head(image, prior, relative, mask.float())
    assert torch.equal(f0, f3)
    torch.testing.assert_close(head.encode(image, prior, relative, mask), f0)


def test_gradients_reach_every_parameter():
    head = _randomise_last_layer(ResidualHead(d_max=80.0))
    image, prior, relative, mask = _inputs()
    init, features = head(image, prior, relative, mask)
    (init.mean() + features.square().mean()).backward()
    for name, p in head.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name
    # untrained: the zero last layer still learns (its gradient is the features times the loss gradient)
    fresh = ResidualHead(d_max=80.0)
    image.requires_grad_()
    fresh(image, prior, relative, mask)[0].mean().backward()
    assert fresh.residual.weight.grad.abs().sum() > 0 and fresh.residual.bias.grad.abs().sum() > 0


def test_default_size_and_stride():
    head = ResidualHead()
    assert head.features == (16, 32, 48, 64) and head.stride == 8 and head.out_channels == 16
    assert sum(p.numel() for p in head.parameters()) == 196_657  # derived layer by layer in tests/test_oasisdc.py
    assert "features=(16, 32, 48, 64)" in repr(head)


def test_grey_images_float64_and_batch_independence():
    head = _randomise_last_layer(ResidualHead(in_image_channels=1, features=(4, 8), d_max=10.0)).double()
    image, prior, relative, mask = _inputs(b=3, channels=1, d_max=10.0, dtype=torch.float64)
    init, features = head(image, prior, relative, mask)
    assert init.dtype == torch.float64 and features.dtype == torch.float64
    for i in range(3):
        one, _ = head(image[i : i + 1], prior[i : i + 1], relative[i : i + 1], mask[i : i + 1])
        torch.testing.assert_close(one, init[i : i + 1])


def test_autocast():
    head = _randomise_last_layer(ResidualHead())
    image, prior, relative, mask = _inputs()
    ref, _ = head(image, prior, relative, mask)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        init, features = head(image, prior, relative, mask)
    assert init.dtype == torch.float32 and torch.isfinite(init).all()
    assert float((init - ref).detach().abs().max()) < 0.5  # metres, for a bfloat16 network


def test_bad_arguments_raise_clear_errors():
    with pytest.raises(ValueError, match="d_max must be a positive finite number"):
        ResidualHead(d_max=0.0)
    with pytest.raises(ValueError, match="d_max must be a positive finite number"):
        ResidualHead(d_max=-1)
    with pytest.raises(ValueError, match="features must be a non-empty sequence"):
        ResidualHead(features=())
    with pytest.raises(ValueError, match="every entry of features must be a positive integer"):
        ResidualHead(features=(16, 0))
    with pytest.raises(ValueError, match="residual_gain must be a positive finite number"):
        ResidualHead(residual_gain=0.0)
    with pytest.raises(ValueError, match="in_image_channels must be a positive integer"):
        ResidualHead(in_image_channels=0)
    head = ResidualHead(features=(4, 8))
    image, prior, relative, mask = _inputs()
    with pytest.raises(ValueError, match=r"image must have shape \(B, 3, H, W\) \(in_image_channels=3\)"):
        head(image[:, :2], prior, relative, mask)
    with pytest.raises(ValueError, match=r"prior must have shape \(B, 1, H, W\)"):
        head(image, prior.expand(2, 2, -1, -1), relative, mask)
    with pytest.raises(ValueError, match="relative must have the batch size and spatial size of image"):
        head(image, prior, relative[..., 1:, :], mask)
    with pytest.raises(ValueError, match="mask must have the batch size"):
        head(image, prior, relative, mask[:1])
    with pytest.raises(TypeError, match="mask must be a bool or floating point tensor"):
        head(image, prior, relative, mask.long())
    with pytest.raises(TypeError, match="image must be a torch.Tensor"):
        head(np.zeros((2, 3, 21, 34)), prior, relative, mask)


def test_torch_export_and_compile():
    head = _randomise_last_layer(ResidualHead(features=(4, 8, 8), d_max=10.0)).eval()
    args = _inputs(b=1, h=16, w=24, d_max=10.0)
    args = (*args[:3], args[3].float())
    program = torch.export.export(head, args)
    for got, want in zip(program.module()(*args), head(*args), strict=True):
        torch.testing.assert_close(got, want)
    compiled = torch.compile(head, backend="aot_eager", fullgraph=True)
    for got, want in zip(compiled(*args), head(*args), strict=True):
        torch.testing.assert_close(got, want)


def test_onnx_export_matches(tmp_path):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxscript")
    ort = pytest.importorskip("onnxruntime")
    head = _randomise_last_layer(ResidualHead(features=(4, 8, 8), d_max=10.0)).eval()
    image, prior, relative, mask = _inputs(b=1, h=13, w=19, d_max=10.0)
    args = (image, prior, relative, mask.float())
    path = tmp_path / "head.onnx"
    torch.onnx.export(head, args, dynamo=True, verbose=False).save(str(path))
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    names = [i.name for i in session.get_inputs()]
    outs = session.run(None, dict(zip(names, [a.numpy() for a in args], strict=True)))
    for got, want in zip(outs, head(*args), strict=True):
        np.testing.assert_allclose(got, want.detach().numpy(), rtol=1e-4, atol=1e-5)


def test_features_keep_their_scale_whatever_the_convolution_weights():
    # group normalisation after every convolution: scaling a convolution's weights and bias changes nothing
    # downstream, so an optimiser's drift cannot turn the stack into an amplifier (docs/model.md)
    head = ResidualHead(features=(8, 16, 24), d_max=80.0)
    image, prior, relative, mask = _inputs()
    ref = head.encode(image, prior, relative, mask)
    with torch.no_grad():
        for module in head.modules():
            if isinstance(module, torch.nn.Conv2d) and module is not head.residual:
                module.weight.mul_(10.0)
                module.bias.mul_(10.0)
    torch.testing.assert_close(head.encode(image, prior, relative, mask), ref, rtol=1e-4, atol=1e-4)
