"""Key conversion from the transformers layout (``*-hf`` releases) to the official Depth Anything V2 layout.

The ``model.safetensors`` of the ``depth-anything/Depth-Anything-V2-*-hf`` repositories holds the weights of
transformers' ``DepthAnythingForDepthEstimation``: ``backbone.*`` (a DINOv2 with split query / key / value),
``neck.*`` (reassemble and fusion stages) and ``head.*``. Both spellings of the attention and SwiGLU weights are
understood: the one on disk (``attention.attention.query``, ``attention.output.dense``, ``mlp.weights_in``) and the
one of a live transformers 5 model (``attention.q_proj``, ``attention.o_proj``, ``mlp.gate_proj`` / ``up_proj``).
"""

from __future__ import annotations

import re
from collections.abc import Callable

import torch

__all__ = ["from_transformers_layout", "is_transformers_layout"]

_LAYER = re.compile(r"^backbone\.encoder\.layer\.(\d+)\.(.+)$")
_QKV = {  # transformers name -> (slot in qkv, parameter)
    "attention.attention.query": 0,
    "attention.attention.key": 1,
    "attention.attention.value": 2,
    "attention.q_proj": 0,
    "attention.k_proj": 1,
    "attention.v_proj": 2,
}
_GATE_UP = {"mlp.gate_proj": 0, "mlp.up_proj": 1}  # transformers 5 split of the SwiGLU input projection
_BLOCK_RENAMES = {
    "norm1": "norm1",
    "norm2": "norm2",
    "attention.output.dense": "attn.proj",
    "attention.o_proj": "attn.proj",
    "mlp.fc1": "mlp.fc1",
    "mlp.fc2": "mlp.fc2",
    "mlp.weights_in": "mlp.w12",
    "mlp.weights_out": "mlp.w3",
    "mlp.down_proj": "mlp.w3",
}
_LAYER_SCALES = {"layer_scale1.lambda1": "ls1.gamma", "layer_scale2.lambda1": "ls2.gamma"}
_FIXED = {
    "backbone.embeddings.cls_token": "pretrained.cls_token",
    "backbone.embeddings.mask_token": "pretrained.mask_token",
    "backbone.embeddings.position_embeddings": "pretrained.pos_embed",
    "backbone.embeddings.patch_embeddings.projection.weight": "pretrained.patch_embed.proj.weight",
    "backbone.embeddings.patch_embeddings.projection.bias": "pretrained.patch_embed.proj.bias",
    "backbone.layernorm.weight": "pretrained.norm.weight",
    "backbone.layernorm.bias": "pretrained.norm.bias",
    "head.conv1.weight": "depth_head.scratch.output_conv1.weight",
    "head.conv1.bias": "depth_head.scratch.output_conv1.bias",
    "head.conv2.weight": "depth_head.scratch.output_conv2.0.weight",
    "head.conv2.bias": "depth_head.scratch.output_conv2.0.bias",
    "head.conv3.weight": "depth_head.scratch.output_conv2.2.weight",
    "head.conv3.bias": "depth_head.scratch.output_conv2.2.bias",
}
# The fusion stage runs from the coarsest map, so its layer j is refinenet(4 - j); the convs are 0-based.
_NECK: list[tuple[re.Pattern[str], Callable[..., str]]] = [
    (
        re.compile(r"^neck\.reassemble_stage\.layers\.(\d)\.projection\.(weight|bias)$"),
        lambda i, p: f"depth_head.projects.{i}.{p}",
    ),
    (
        re.compile(r"^neck\.reassemble_stage\.layers\.(\d)\.resize\.(weight|bias)$"),
        lambda i, p: f"depth_head.resize_layers.{i}.{p}",
    ),
    (re.compile(r"^neck\.convs\.(\d)\.weight$"), lambda i: f"depth_head.scratch.layer{int(i) + 1}_rn.weight"),
    (
        re.compile(r"^neck\.fusion_stage\.layers\.(\d)\.projection\.(weight|bias)$"),
        lambda j, p: f"depth_head.scratch.refinenet{4 - int(j)}.out_conv.{p}",
    ),
    (
        re.compile(r"^neck\.fusion_stage\.layers\.(\d)\.residual_layer(\d)\.convolution(\d)\.(weight|bias)$"),
        lambda j, r, c, p: f"depth_head.scratch.refinenet{4 - int(j)}.resConfUnit{r}.conv{c}.{p}",
    ),
]


def is_transformers_layout(state_dict: dict[str, torch.Tensor]) -> bool:
    """Whether ``state_dict`` is in the transformers layout (``backbone.embeddings.*`` keys)."""
    return any(k.startswith("backbone.embeddings.") for k in state_dict)


def _neck_key(key: str) -> str | None:
    for pattern, rename in _NECK:
        m = pattern.match(key)
        if m is not None:
            return rename(*m.groups())
    return None


def from_transformers_layout(state_dict: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Rename a transformers-layout Depth Anything state dict to the official ``pretrained.*`` / ``depth_head.*`` one.

    Query, key and value are concatenated (in that order, along the output dimension) into ``attn.qkv``; a split
    SwiGLU gate / up projection is concatenated into ``mlp.w12``. Keys that have no counterpart are kept under their
    own name, so that a strict load reports them. A missing ``mask_token`` (a backbone built without one) is filled
    with zeros: the official model never uses it at inference.

    Args:
        state_dict: the tensors of a ``DepthAnythingForDepthEstimation`` (``backbone.*``, ``neck.*``, ``head.*``).

    Returns:
        A new dict in the official layout (the tensors are shared where no concatenation was needed).

    Raises:
        ValueError: if a layer holds only part of its query / key / value (or gate / up) projections.

    Examples:
        >>> sd = {f"backbone.encoder.layer.0.attention.attention.{n}.bias": torch.full((2,), float(i))
        ...       for i, n in enumerate(("query", "key", "value"))}
        >>> sd["backbone.embeddings.cls_token"] = torch.zeros(1, 1, 2)
        >>> out = from_transformers_layout(sd)
        >>> out["pretrained.blocks.0.attn.qkv.bias"].tolist()
        [0.0, 0.0, 1.0, 1.0, 2.0, 2.0]

    """
    out: dict[str, torch.Tensor] = {}
    parts: dict[str, dict[int, torch.Tensor]] = {}  # target key -> slot -> tensor
    for key, value in state_dict.items():
        if key in _FIXED:
            out[_FIXED[key]] = value
            continue
        m = _LAYER.match(key)
        if m is not None:
            layer, rest = m.groups()
            module, _, param = rest.rpartition(".")
            prefix = f"pretrained.blocks.{layer}."
            if rest in _LAYER_SCALES:
                out[prefix + _LAYER_SCALES[rest]] = value
                continue
            if module in _QKV:
                parts.setdefault(f"{prefix}attn.qkv.{param}", {})[_QKV[module]] = value
                continue
            if module in _GATE_UP:
                parts.setdefault(f"{prefix}mlp.w12.{param}", {})[_GATE_UP[module]] = value
                continue
            if module in _BLOCK_RENAMES:
                out[f"{prefix}{_BLOCK_RENAMES[module]}.{param}"] = value
                continue
        new = _neck_key(key) if key.startswith("neck.") else None
        out[new if new is not None else key] = value
    for target, slots in parts.items():
        need = 3 if ".attn.qkv." in target else 2
        if sorted(slots) != list(range(need)):
            what = "query / key / value" if need == 3 else "gate / up"
            raise ValueError(
                f"the transformers checkpoint holds only part of the {what} projections for {target} "
                f"(slots {sorted(slots)} of {list(range(need))})."
            )
        out[target] = torch.cat([slots[i] for i in range(need)], dim=0)
    if "pretrained.cls_token" in out and "pretrained.mask_token" not in out:
        cls = out["pretrained.cls_token"]
        out["pretrained.mask_token"] = cls.new_zeros(1, cls.shape[-1])
    return out
