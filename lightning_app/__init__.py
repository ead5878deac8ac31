"""The oasis-dc Lightning core: training, data, checkpoints, evaluation; :mod:`lightning_app.commands`: the CLI."""
