"""``oasis-dc fit | validate | test | predict``: the Lightning command line over the OASIS-DC module and data."""

from __future__ import annotations

import warnings
from pathlib import Path

from lightning.pytorch.cli import LightningCLI

from lightning_app.datamodule import DepthCompletionDataModule
from lightning_app.module import OASISLitModule

__all__ = ["CONFIG_DIR", "OASISCLI", "lightning_main", "resolve_config"]

CONFIG_DIR = Path(__file__).resolve().parent / "configs"


class OASISCLI(LightningCLI):
    """``LightningCLI`` with the OASIS-DC defaults: a checkpoint of the last step, seeded runs, atomic saves.

    The configs of regimes with held-out frames add a checkpoint on the validation RMSE (``val/rmse_mm``). Every
    checkpoint is saved through :class:`~lightning_app.checkpoint_io.AtomicCheckpointIO` (written beside its target,
    synced and renamed: a full disk leaves the previous checkpoint, never a truncated one); ``--trainer.plugins``
    replaces that default, so a run that passes its own plugins should list it among them.
    """

    def add_arguments_to_parser(self, parser) -> None:
        parser.set_defaults(
            {
                "trainer.callbacks": [
                    {
                        "class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                        "init_args": {"save_last": True, "filename": "{step}"},
                    }
                ],
                "trainer.plugins": [{"class_path": "lightning_app.checkpoint_io.AtomicCheckpointIO"}],
            }
        )


def resolve_config(value: str) -> str:
    """A config path as given, or the name of a bundled config (``kitti_1shot`` -> ``configs/kitti_1shot.yaml``)."""
    path = Path(value)
    if path.exists():
        return str(path)
    bundled = CONFIG_DIR / (value if value.endswith((".yaml", ".yml")) else f"{value}.yaml")
    if bundled.exists():
        return str(bundled)
    names = sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))
    raise FileNotFoundError(f"config {value!r} is neither a file nor a bundled config; bundled: {', '.join(names)}.")


def _with_resolved_configs(argv: list[str]) -> list[str]:
    out, i = [], 0
    while i < len(argv):
        arg = argv[i]
        if arg in ("--config", "-c") and i + 1 < len(argv):
            out += [arg, resolve_config(argv[i + 1])]
            i += 2
            continue
        if arg.startswith("--config="):
            out.append("--config=" + resolve_config(arg.split("=", 1)[1]))
        else:
            out.append(arg)
        i += 1
    return out


def lightning_main(argv: list[str]) -> int:
    """Run ``LightningCLI`` on ``argv`` (a subcommand first: fit, validate, test or predict)."""
    with warnings.catch_warnings():
        # we pass the parsed sys.argv on as ``args`` on purpose (after resolving bundled config names)
        warnings.filterwarnings("ignore", message="LightningCLI's args parameter is intended")
        OASISCLI(
            OASISLitModule,
            DepthCompletionDataModule,
            args=_with_resolved_configs(argv),
            seed_everything_default=0,
            save_config_kwargs={"overwrite": True},
            auto_configure_optimizers=False,
        )
    return 0
