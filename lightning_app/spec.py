"""The model spec: an :class:`~oasis_modules.OASISDC`'s architecture as plain data, saved with every checkpoint.

:class:`~lightning_app.module.OASISLitModule` saves :func:`model_spec_of` its model in its hyper-parameters, so a
checkpoint rebuilds a custom model (:func:`build_model`) without being given it. The spec records what the
constructors need, not the learned values: those are the checkpoint's ``state_dict``.

Versions (:data:`MODEL_SPEC_VERSION`):

* 1 (a spec without ``version``): a head without the monocular map at its encoder input, without group
  normalisation and with an unbounded residual. Its weights do not fit this architecture: refused, naming both
  versions.
* 2: the monocular map ``E`` at the head's encoder input, group normalisation, a tanh-bounded residual; the refiner
  read the decoder's features (``guidance`` not recorded).
* 3: as 2, with the head's ``guidance`` recorded (default the encoder's features). A version-2 spec builds
  ``guidance="decoder"``: the same weights, the features it was trained with.

The ``anchor_filter`` entry (a :class:`~oasis_modules.TrustedAnchors` or ``None``) may be absent (no filter), and so
may its ``min_votes`` (the one-vote rule) and ``use_image`` (the sparse map alone, no image cue).
"""

from __future__ import annotations

from typing import Any

import torch

from oasis_modules.oasisdc import OASISDC

__all__ = ["MODEL_SPEC_VERSION", "build_model", "model_spec_of"]

MODEL_SPEC_VERSION = 3
"""The architecture version :func:`model_spec_of` saves; :func:`build_model` also reads version 2 (the module's
docstring says what each version holds)."""


def model_spec_of(model: OASISDC) -> dict:
    """The architecture of ``model`` as plain data (initial values of learned quantities are not needed).

    Args:
        model: the network.

    Returns:
        A dict of plain values (numbers, strings, lists, ``None``) that :func:`build_model` turns back into the same
        architecture, with ``"version"`` :data:`MODEL_SPEC_VERSION`.

    """
    head, refiner, prior = model.head, model.refiner, model.prior
    return {
        "version": MODEL_SPEC_VERSION,
        "d_max": model.d_max,
        "use_residual": model.use_residual,
        "use_scale": model.use_scale,
        "prior": {"space": prior.space, "robust": prior.robust, "tol": prior.tol, "max_iter": prior.max_iter},
        "head": {
            "in_image_channels": head.in_image_channels,
            "features": list(head.features),
            "residual_gain": head.residual_gain,
            "guidance": head.guidance,
        },
        "refiner": {
            "kernel_sizes": list(refiner.kernel_sizes),
            "iterations": refiner.iterations,
            "embed_dim": refiner.embed_dim,
        },
        "anchor_filter": _filter_spec(model.anchor_filter),
    }


def _filter_spec(f: Any) -> dict | None:
    """The ``anchor_filter`` entry of a spec: a :class:`~oasis_modules.TrustedAnchors`'s settings, or ``None``."""
    if f is None:
        return None
    offset = None if f.lidar_offset is None else list(f.lidar_offset)
    k = None if f.intrinsics is None else f.intrinsics.tolist()
    return {"window": list(f.window), "min_parallax": f.min_parallax, "min_votes": f.min_votes, "lidar_offset": offset,
            "intrinsics": k, "use_image": f.use_image}  # fmt: skip


def _build_filter(filt: dict | None) -> Any:
    """The :class:`~oasis_modules.TrustedAnchors` of a spec's ``anchor_filter`` entry, or ``None``."""
    if filt is None:
        return None
    from oasis_modules import TrustedAnchors

    k = filt.get("intrinsics")
    return TrustedAnchors(
        filt["window"],  # an int (a square window) or a [rows, columns] list
        filt["min_parallax"],
        filt["lidar_offset"],
        None if k is None else torch.tensor(k),
        min_votes=filt.get("min_votes", 1),  # absent: the one-vote rule
        use_image=filt.get("use_image", False),  # absent: the sparse map alone
    )


def build_model(spec: dict) -> OASISDC:
    """An :class:`~oasis_modules.OASISDC` of the architecture ``spec`` (see :func:`model_spec_of`).

    A version-2 spec (no ``guidance`` recorded) builds the head it was trained with, ``guidance="decoder"``: the
    weights are the same, only the refiner's features differ.

    Args:
        spec: a spec of version 2 or :data:`MODEL_SPEC_VERSION`, as :func:`model_spec_of` returns it.

    Returns:
        The model, freshly initialised (load the checkpoint's ``state_dict`` into it).

    Raises:
        ValueError: for a spec of version 1 (a spec without ``version``) or of an unknown version, naming both
            versions: its weights do not fit this architecture.

    """
    from oasis_modules import HyperbolicAffinityRefiner, PoissonPrior, ResidualHead

    version = spec.get("version", 1)
    if version == 2:  # the same weights; the refiner read the decoder's features then
        spec = {**spec, "version": MODEL_SPEC_VERSION, "head": {**spec["head"], "guidance": "decoder"}}
        version = MODEL_SPEC_VERSION
    if version != MODEL_SPEC_VERSION:
        raise ValueError(
            f"this checkpoint holds an OASIS-DC of architecture version {version}, but this oasis-dc builds version "
            f"{MODEL_SPEC_VERSION} (from version 2 on, the head's encoder also reads the monocular map, its "
            "convolutions are group-normalised and its residual is tanh-bounded): its weights do not fit; fine-tune "
            "again with this version."
        )
    d_max = float(spec["d_max"])
    head = ResidualHead(d_max=d_max, **{**spec["head"], "features": tuple(spec["head"]["features"])})
    refiner = HyperbolicAffinityRefiner(
        head.out_channels, d_max=d_max, **{**spec["refiner"], "kernel_sizes": tuple(spec["refiner"]["kernel_sizes"])}
    )
    prior = PoissonPrior(d_max=d_max, **spec["prior"])
    filt = _build_filter(spec.get("anchor_filter"))
    return OASISDC(prior, head, refiner, spec["use_residual"], spec["use_scale"], d_max=d_max, anchor_filter=filt)
