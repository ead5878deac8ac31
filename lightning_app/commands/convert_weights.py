"""``oasis-dc convert-weights IN OUT.safetensors``: check a Depth Anything V2 checkpoint and rewrite it as safetensors.

A user error (a bad option, a missing or unreadable checkpoint, an output that cannot be written) prints one line and
exits with status 2, as every ``oasis-dc`` command; a warning of the conversion (a kind guessed from the file name
only) prints as one ``warning: ...`` line.
"""

from __future__ import annotations

from pathlib import Path

from lightning_app.commands import _args

__all__ = ["convert_weights_main"]


def convert_weights_main(argv: list[str]) -> int:
    """``oasis-dc convert-weights IN OUT.safetensors``: check a checkpoint and rewrite it as safetensors.

    A user error prints one line and returns 2. A warning of the conversion (the file's name suggests a kind, but
    nothing in the file says so, so none is recorded: ``--kind`` states it) prints, under ``oasis-dc``
    (:func:`lightning_app.commands.cli.main`), as one ``warning: ...`` line on stderr, as every command's warnings do.
    """
    parser = _args.CommandParser(
        prog="oasis-dc convert-weights",
        description="Check a Depth Anything V2 checkpoint (.pth/.pt/.safetensors, official or transformers layout) "
        "against the model and rewrite it as .safetensors, with its encoder, kind and source SHA-256 as metadata.",
        formatter_class=_args.DefaultsHelpFormatter,
    )
    parser.add_argument("src", type=Path, help="the checkpoint to convert")
    parser.add_argument("dst", type=Path, help="the .safetensors file to write")
    encoders = _args.MDE_ENCODERS
    parser.add_argument("--encoder", choices=encoders, help="expected encoder (default: detected from the shapes)")
    parser.add_argument(
        "--kind",
        choices=_args.MDE_KINDS,
        help="record the kind (default: what the file's metadata or config says, if anything; a guess from the "
        "file name alone is only a warning)",
    )
    parser.add_argument(
        "--max-depth",
        type=float,
        help="record the range of a metric model, metres (default: what the file's metadata or config says; with "
        "--kind metric and an official file name, its range, hypersim 20 or vkitti 80, recorded with a warning that "
        "it is a guess from the name)",
    )
    parser.add_argument("--sha256", help="expected SHA-256 of the source file (default: not checked)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing destination")
    args = parser.parse_args(argv)
    error: BaseException | str | None = None
    try:
        _args.check_input_file("src", args.src, "a checkpoint file (.pth/.pt/.safetensors)")
        _args.check_output_path("dst", args.dst, "the .safetensors file to write")
        from oasis_modules.mde import convert_checkpoint

        # its warnings (a kind guessed from the name) print as `oasis-dc`'s one warning line (cli.main)
        meta = convert_checkpoint(
            args.src,
            args.dst,
            encoder=args.encoder,
            kind=args.kind,
            max_depth=args.max_depth,
            sha256=args.sha256,
            overwrite=args.overwrite,
        )
    except OSError as err:
        error = err
        if err.errno is not None and err.filename is not None and Path(err.filename) != args.src:
            # the system names the hidden temporary file beside the destination: name the destination instead
            error = f"dst: cannot write {str(args.dst)!r} ({err.strerror or err})"
    except _args.mde_input_errors() as err:
        error = err
    if error is not None:
        return _args.fail(parser.prog, error)
    kind = meta.get("kind", "unrecorded")
    print(f"wrote {args.dst} (encoder {meta['encoder']}, kind {kind}, from {meta['source']} {meta['source_sha256']})")
    return 0
