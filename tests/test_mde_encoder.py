"""Kornia's DINOv2, as DepthAnythingV2 builds it, against the official layout and an independent reference."""

import pytest
import torch
from _mde_helpers import OFFICIAL, fill_random_, meta_model, official_layout, random_model
from _mde_reference import ref_block, ref_encoder


@pytest.fixture(scope="module")
def vits():
    return random_model("vits", seed=1)


@pytest.mark.parametrize("encoder", ["vits", "vitb", "vitl", "vitg"])
def test_encoder_keys_and_shapes_are_the_official_ones(encoder):
    model = meta_model(encoder)
    found = {k: tuple(v.shape) for k, v in model.pretrained.state_dict().items()}
    expected = {k[len("pretrained.") :]: v for k, v in official_layout(encoder).items() if k.startswith("pretrained.")}
    assert found == expected
    assert not any("register" in k for k in found)  # DINOv2 "with registers" adds tokens; Depth Anything has none
    assert model.pretrained.num_tokens == 1 and model.pretrained.patch_size == 14


@pytest.mark.parametrize("size", [(56, 70), (42, 42), (70, 28)])
def test_intermediate_layers_match_the_reference(vits, size):
    x = torch.randn(2, 3, *size, generator=torch.Generator().manual_seed(0))
    layers = OFFICIAL["vits"][5]
    with torch.no_grad():
        got = vits.pretrained.get_intermediate_layers(x, list(layers), return_class_token=True)
        ref = ref_encoder(vits.state_dict(), x, layers, heads=6)
    assert len(got) == 4
    for (tokens, cls), (ref_tokens, ref_cls) in zip(got, ref, strict=True):
        assert tokens.shape == (2, (size[0] // 14) * (size[1] // 14), 384)
        torch.testing.assert_close(tokens, ref_tokens, rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(cls, ref_cls, rtol=1e-4, atol=1e-4)


def test_positional_embedding_is_kept_at_518_and_interpolated_otherwise(vits):
    enc = vits.pretrained
    tokens = torch.zeros(1, 37 * 37 + 1, 384)
    assert enc.interpolate_pos_encoding(tokens, 518, 518) is enc.pos_embed  # the training size: unchanged
    small = enc.interpolate_pos_encoding(torch.zeros(1, 4 * 5 + 1, 384), 56, 70)
    assert small.shape == (1, 21, 384)
    torch.testing.assert_close(small[:, 0], enc.pos_embed[:, 0])  # the class token's embedding is not resampled


def test_training_size_matches_the_reference_without_interpolation(vits):
    x = torch.randn(1, 3, 518, 518, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        got = vits.pretrained.get_intermediate_layers(x, [11], return_class_token=True)
        ref = ref_encoder(vits.state_dict(), x, [11], heads=6)
    torch.testing.assert_close(got[0][0], ref[0][0], rtol=1e-4, atol=2e-4)


def test_vitg_block_is_swiglu_and_matches_the_reference():
    block = meta_model("vitg").pretrained.blocks[0].to_empty(device="cpu")
    fill_random_(block, seed=3)
    sd = {f"b.{k}": v for k, v in block.state_dict().items()}
    assert sd["b.mlp.w12.weight"].shape == (2 * 4096, 1536) and sd["b.mlp.w3.weight"].shape == (1536, 4096)
    x = torch.randn(2, 7, 1536, generator=torch.Generator().manual_seed(4))
    with torch.no_grad():
        torch.testing.assert_close(block(x), ref_block(x, sd, "b.", heads=24), rtol=1e-4, atol=1e-4)
