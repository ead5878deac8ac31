import pytest
import torch
from _mde_helpers import OFFICIAL, fill_random_, official_layout
from _mde_reference import ref_head

from oasis_modules.mde import DPTHead


def _head(encoder="vits", activation="relu", seed=0):
    d, _, _, features, out_channels, _, _ = OFFICIAL[encoder]
    return fill_random_(DPTHead(d, features, out_channels, activation=activation), seed).eval()


@pytest.mark.parametrize("encoder", ["vits", "vitb", "vitl", "vitg"])
def test_keys_and_shapes_are_the_official_depth_head(encoder):
    d, _, _, features, out_channels, _, _ = OFFICIAL[encoder]
    with torch.device("meta"):
        head = DPTHead(d, features, out_channels)
    found = {f"depth_head.{k}": tuple(v.shape) for k, v in head.state_dict().items()}
    assert found == {k: v for k, v in official_layout(encoder).items() if k.startswith("depth_head.")}


@pytest.mark.parametrize(("grid", "activation"), [((4, 5), "relu"), ((3, 3), "sigmoid"), ((1, 2), "relu")])
def test_matches_the_reference_and_returns_14_pixels_per_patch(grid, activation):
    head = _head(activation=activation, seed=1)
    h, w = grid
    g = torch.Generator().manual_seed(0)
    tokens = [torch.randn(2, h * w, 384, generator=g) for _ in range(4)]
    with torch.no_grad():
        out = head(tokens, h, w)
        ref = ref_head(
            {f"depth_head.{k}": v for k, v in head.state_dict().items()}, tokens, h, w, activation == "sigmoid"
        )
    assert out.shape == (2, 1, 14 * h, 14 * w)
    torch.testing.assert_close(out, ref, rtol=1e-4, atol=1e-5)
    if activation == "sigmoid":
        assert out.min() > 0 and out.max() < 1
    else:
        assert out.min() >= 0 and out.max() > 0


def test_bad_tokens_and_options_are_refused():
    head = _head()
    tokens = [torch.zeros(1, 20, 384)] * 4
    with pytest.raises(ValueError, match=r"tokens\[0\] must have shape \(B, 4 \* 4, 384\), got \(1, 20, 384\)"):
        head(tokens, 4, 4)
    with pytest.raises(ValueError, match="must hold the 4 encoder outputs, got 3"):
        head(tokens[:3], 4, 5)
    with pytest.raises(ValueError, match="out_channels must hold 4 channel counts, got 3"):
        DPTHead(8, 8, (4, 4, 4))
    with pytest.raises(ValueError, match="activation must be one of .*got 'tanh'"):
        DPTHead(8, 8, (4, 4, 4, 4), activation="tanh")
    with pytest.raises(ValueError, match="features must be an integer >= 2, got 0"):
        DPTHead(8, 0, (4, 4, 4, 4))
    assert "activation='relu'" in repr(head)
