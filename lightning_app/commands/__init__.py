"""The ``oasis-dc`` commands: one module a command, the dispatcher (:mod:`~lightning_app.commands.cli`) and helpers.

A command reads its options, checks them and calls the Lightning core (:mod:`lightning_app`) and the library
(:mod:`oasis_modules`); the core never imports a command. Shared argument helpers live in ``_args.py``, the
process's set-up in ``_process.py``.
"""
