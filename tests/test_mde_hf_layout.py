"""The transformers layout (``*-hf`` releases): key conversion, and a cross-check against transformers itself.

The cross-checks need the optional ``transformers`` package and skip without it; the others do not.
"""

import json

import pytest
import safetensors.torch
import torch
from _mde_helpers import fill_random_, random_model
from kornia.feature.dedode.transformer.layers import SwiGLUFFNFused

from oasis_modules.mde import CheckpointError, from_transformers_layout, is_transformers_layout, load_depth_anything_v2


def _to_hf_v4(sd):
    """The official layout renamed to what a ``*-hf`` model.safetensors holds (written from its key list)."""
    out = {}
    fixed = {
        "pretrained.cls_token": "backbone.embeddings.cls_token",
        "pretrained.mask_token": "backbone.embeddings.mask_token",
        "pretrained.pos_embed": "backbone.embeddings.position_embeddings",
        "pretrained.patch_embed.proj.weight": "backbone.embeddings.patch_embeddings.projection.weight",
        "pretrained.patch_embed.proj.bias": "backbone.embeddings.patch_embeddings.projection.bias",
        "pretrained.norm.weight": "backbone.layernorm.weight",
        "pretrained.norm.bias": "backbone.layernorm.bias",
    }
    block = {"attn.proj": "attention.output.dense", "ls1.gamma": "layer_scale1.lambda1"}
    block.update({"ls2.gamma": "layer_scale2.lambda1", "norm1": "norm1", "norm2": "norm2"})
    block.update({"mlp.fc1": "mlp.fc1", "mlp.fc2": "mlp.fc2"})
    for k, v in sd.items():
        parts = k.split(".")
        if k in fixed:
            out[fixed[k]] = v
        elif k.startswith("pretrained.blocks."):
            i, rest = parts[2], ".".join(parts[3:])
            pre = f"backbone.encoder.layer.{i}."
            if rest.startswith("attn.qkv."):
                for name, chunk in zip(("query", "key", "value"), v.chunk(3, dim=0), strict=True):
                    out[f"{pre}attention.attention.{name}.{parts[-1]}"] = chunk
            else:
                module = rest.rsplit(".", 1)[0] if not rest.endswith("gamma") else rest
                tail = "" if rest.endswith("gamma") else "." + parts[-1]
                out[pre + block[module] + tail] = v
        elif k.startswith("depth_head.projects."):
            out[f"neck.reassemble_stage.layers.{parts[2]}.projection.{parts[3]}"] = v
        elif k.startswith("depth_head.resize_layers."):
            out[f"neck.reassemble_stage.layers.{parts[2]}.resize.{parts[3]}"] = v
        elif k.endswith("_rn.weight"):
            out[f"neck.convs.{int(parts[2][5]) - 1}.weight"] = v
        elif ".refinenet" in k:
            j = 4 - int(parts[2][-1])
            if parts[3] == "out_conv":
                out[f"neck.fusion_stage.layers.{j}.projection.{parts[4]}"] = v
            else:
                unit, conv = parts[3][-1], parts[4][-1]
                out[f"neck.fusion_stage.layers.{j}.residual_layer{unit}.convolution{conv}.{parts[5]}"] = v
        else:
            head = {"output_conv1": "conv1", "output_conv2.0": "conv2", "output_conv2.2": "conv3"}
            out["head." + head[".".join(parts[2:-1])] + "." + parts[-1]] = v
    return out


def test_conversion_inverts_the_hf_renaming_exactly():
    sd = random_model("vits", seed=1).state_dict()
    hf = _to_hf_v4(sd)
    assert len(hf) == len(sd) + 12 * 4 and is_transformers_layout(hf) and not is_transformers_layout(sd)
    back = from_transformers_layout(hf)
    assert back.keys() == sd.keys() and all(torch.equal(back[k], sd[k]) for k in sd)


def test_hf_file_without_config_loads_and_unknown_keys_are_reported(tmp_path):
    model = random_model("vits", seed=2)
    hf = _to_hf_v4(model.state_dict())
    safetensors.torch.save_file(hf, tmp_path / "model.safetensors")
    loaded = load_depth_anything_v2(tmp_path / "model.safetensors")
    x = torch.randn(1, 3, 28, 42)
    with torch.no_grad():
        torch.testing.assert_close(loaded(x), model(x), rtol=0, atol=0)
    hf["backbone.embeddings.register_tokens"] = torch.zeros(1, 4, 384)
    safetensors.torch.save_file(hf, tmp_path / "reg.safetensors")
    expected = r"unexpected \(1\):\n    backbone\.embeddings: 1 key\(s\), e\.g\. backbone\.embeddings\.register_tokens"
    with pytest.raises(CheckpointError, match=expected):
        load_depth_anything_v2(tmp_path / "reg.safetensors")


def test_partial_qkv_is_refused():
    sd = {"backbone.embeddings.cls_token": torch.zeros(1, 1, 4)}
    sd["backbone.encoder.layer.3.attention.attention.query.weight"] = torch.zeros(4, 4)
    sd["backbone.encoder.layer.3.attention.attention.value.weight"] = torch.zeros(4, 4)
    with pytest.raises(ValueError, match=r"only part of the query / key / value .*blocks\.3\.attn\.qkv\.weight"):
        from_transformers_layout(sd)


try:
    import transformers
except ImportError:  # an optional dev dependency
    transformers = None
needs_transformers = pytest.mark.skipif(transformers is None, reason="transformers is not installed")


def _hf_model(kind="relative", max_depth=1, out_indices=(3, 6, 9, 12), seed=3):
    backbone = transformers.Dinov2Config(
        image_size=518, patch_size=14, hidden_size=384, num_hidden_layers=12, num_attention_heads=6,
        layerscale_value=1.0, out_indices=list(out_indices), apply_layernorm=True, reshape_hidden_states=False,
    )  # fmt: skip
    config = transformers.DepthAnythingConfig(
        backbone_config=backbone, reassemble_hidden_size=384, neck_hidden_sizes=[48, 96, 192, 384],
        fusion_hidden_size=64, depth_estimation_type=kind, max_depth=max_depth,
    )  # fmt: skip
    return fill_random_(transformers.DepthAnythingForDepthEstimation(config), seed).eval()


@pytest.fixture(scope="module")
def hf_relative(tmp_path_factory):
    folder = tmp_path_factory.mktemp("hf")
    model = _hf_model()
    model.save_pretrained(folder)
    return model, folder


X518 = torch.randn(1, 3, 518, 518, generator=torch.Generator().manual_seed(0))  # no positional interpolation


@needs_transformers
def test_a_saved_transformers_model_loads_and_computes_the_same(hf_relative):
    hf, folder = hf_relative
    assert json.loads((folder / "config.json").read_text())["depth_estimation_type"] == "relative"
    model = load_depth_anything_v2(folder / "model.safetensors")
    assert model.encoder == "vits" and model.kind == "relative"
    with torch.no_grad():
        ours, theirs = model(X518)[:, 0], hf(pixel_values=X518).predicted_depth
    torch.testing.assert_close(ours, theirs, rtol=1e-4, atol=1e-4 * theirs.abs().max().item())


@needs_transformers
def test_live_transformers5_names_convert_too(hf_relative, tmp_path):
    hf, _ = hf_relative
    sd = hf.state_dict()
    assert any(".attention.q_proj." in k for k in sd)  # the in-memory names differ from the saved ones
    safetensors.torch.save_file({k: v.contiguous() for k, v in sd.items()}, tmp_path / "live.safetensors")
    model = load_depth_anything_v2(tmp_path / "live.safetensors")
    with torch.no_grad():
        torch.testing.assert_close(model(X518)[:, 0], hf(pixel_values=X518).predicted_depth, rtol=1e-4, atol=1e-4)


@needs_transformers
def test_metric_config_sets_kind_and_range(tmp_path):
    hf = _hf_model(kind="metric", max_depth=20, seed=4)
    hf.save_pretrained(tmp_path)
    with pytest.raises(CheckpointError, match="holds a metric model \\(so says its config.json\\).*kind='metric'"):
        load_depth_anything_v2(tmp_path / "model.safetensors")
    model = load_depth_anything_v2(tmp_path / "model.safetensors", kind="metric")
    assert model.max_depth == 20.0
    with torch.no_grad():
        ours, theirs = model(X518)[:, 0], hf(pixel_values=X518).predicted_depth
    torch.testing.assert_close(ours, theirs, rtol=1e-4, atol=1e-3)


@needs_transformers
def test_depth_anything_v1_config_is_refused(tmp_path):
    _hf_model(out_indices=(9, 10, 11, 12)).save_pretrained(tmp_path)
    with pytest.raises(CheckpointError, match=r"taps the encoder stages \[9, 10, 11, 12\].*V1 taps the last four"):
        load_depth_anything_v2(tmp_path / "model.safetensors")


@needs_transformers
def test_swiglu_names_of_both_transformers_versions_match_kornia():
    config = transformers.Dinov2Config(hidden_size=64, mlp_ratio=4, use_swiglu_ffn=True)
    hf_mlp = fill_random_(transformers.models.dinov2.modeling_dinov2.Dinov2SwiGLUFFN(config), seed=5)
    live = {f"backbone.encoder.layer.0.mlp.{k}": v for k, v in hf_mlp.state_dict().items()}
    saved = {
        "backbone.encoder.layer.0.mlp.weights_in.weight": torch.cat([hf_mlp.gate_proj.weight, hf_mlp.up_proj.weight]),
        "backbone.encoder.layer.0.mlp.weights_in.bias": torch.cat([hf_mlp.gate_proj.bias, hf_mlp.up_proj.bias]),
        "backbone.encoder.layer.0.mlp.weights_out.weight": hf_mlp.down_proj.weight,
        "backbone.encoder.layer.0.mlp.weights_out.bias": hf_mlp.down_proj.bias,
    }
    x = torch.randn(3, 64)
    for sd in (live, saved):
        converted = from_transformers_layout(sd)
        kornia_mlp = SwiGLUFFNFused(64, 256)
        kornia_mlp.load_state_dict({k.split("mlp.")[1]: v for k, v in converted.items()})
        with torch.no_grad():
            torch.testing.assert_close(kornia_mlp(x), hf_mlp(x))
