"""The monocular prior front end: Depth Anything V2 in PyTorch, loaded from local weights, and map sources.

- :class:`DepthAnythingV2`: Kornia's DINOv2 encoder and a DPT head, in the layout of the official checkpoints;
  ``forward`` is the network, :meth:`DepthAnythingV2.infer` adds the official pre- and post-processing.
- :func:`load_depth_anything_v2`: a local ``.pth`` / ``.safetensors`` (official or transformers layout) into a frozen
  model, safely; :func:`convert_checkpoint` rewrites one as safetensors.
- :class:`RelativeDepthSource`: the protocol the rest of the package uses for the map ``E``, with
  :class:`ModelSource`, :class:`PrecomputedSource` (maps on disk) and :class:`CallableSource`.
"""

from oasis_modules.mde.depth_anything import (
    DEPTH_ANYTHING_V2_CONFIGS,
    KINDS,
    DepthAnythingV2,
    EncoderConfig,
    MonocularPrediction,
)
from oasis_modules.mde.dpt_head import DPTHead
from oasis_modules.mde.errors import MissingDependencyError
from oasis_modules.mde.hf_layout import from_transformers_layout, is_transformers_layout
from oasis_modules.mde.loading import convert_checkpoint, detect_encoder, load_depth_anything_v2
from oasis_modules.mde.maps_io import MAP_SUFFIXES, atomic_write, read_map, write_map
from oasis_modules.mde.preprocess import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    PATCH_SIZE,
    depth_anything_input_size,
    depth_anything_preprocess,
)
from oasis_modules.mde.reading import CheckpointError, file_sha256, read_state_dict
from oasis_modules.mde.sources import (
    MANIFEST_NAME,
    CallableSource,
    ModelSource,
    PrecomputedSource,
    RelativeDepthSource,
    as_relative_source,
    map_key,
)

__all__ = [
    "DEPTH_ANYTHING_V2_CONFIGS",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "KINDS",
    "MANIFEST_NAME",
    "MAP_SUFFIXES",
    "PATCH_SIZE",
    "CallableSource",
    "CheckpointError",
    "DPTHead",
    "DepthAnythingV2",
    "EncoderConfig",
    "ModelSource",
    "MissingDependencyError",
    "MonocularPrediction",
    "PrecomputedSource",
    "RelativeDepthSource",
    "as_relative_source",
    "atomic_write",
    "convert_checkpoint",
    "depth_anything_input_size",
    "depth_anything_preprocess",
    "detect_encoder",
    "file_sha256",
    "from_transformers_layout",
    "is_transformers_layout",
    "load_depth_anything_v2",
    "map_key",
    "read_map",
    "read_state_dict",
    "write_map",
]
