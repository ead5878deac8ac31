"""The bundled configs as LightningCLI reads them: a regime's keys over the base it extends (plain YAML merge)."""

from __future__ import annotations

from pathlib import Path

import yaml

from lightning_app.commands._parser import extended_configs


def merged(base: dict, over: dict) -> dict:
    """``over`` written over ``base``: a mapping merges key by key, anything else (a list too) replaces."""
    out = dict(base)
    for key, value in over.items():
        out[key] = merged(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def composed(path: Path) -> dict:
    """The config ``path`` with the configs it extends (``# extends:``) read first."""
    out: dict = {}
    for file in extended_configs(path):
        out = merged(out, yaml.safe_load(Path(file).read_text()) or {})
    return out
