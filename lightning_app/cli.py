"""The ``oasis-dc`` console script."""

from __future__ import annotations

import argparse
import sys


def _demo(argv: list[str]) -> int:
    from lightning_app.demo import main as demo_main

    return demo_main(argv)


_COMMANDS = {"demo": (_demo, "run the training-free prior on a generated scene and print its errors")}


def main(argv: list[str] | None = None) -> int:
    """Dispatch ``oasis-dc <command> [options]``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="oasis-dc", description="Few-shot depth completion with OASIS-DC.")
    parser.add_argument(
        "command", choices=sorted(_COMMANDS), help="; ".join(f"{k}: {v[1]}" for k, v in _COMMANDS.items())
    )
    if not argv or argv[0] in ("-h", "--help"):
        parser.print_help()
        return 0 if argv else 2
    args, rest = parser.parse_known_args(argv[:1])
    return _COMMANDS[args.command][0](argv[1:] + rest)


if __name__ == "__main__":
    raise SystemExit(main())
