"""Config dataclasses carry their own command-line documentation.

A field declared with :func:`arg` holds its ``--help`` text and, optionally,
``choices``, ``positional=True`` or ``flag="--name"`` (with ``action``) in its
metadata; :func:`sdt.cli.add_dataclass_args` turns the fields into argparse arguments.
"""

from __future__ import annotations

from dataclasses import field


def arg(default, help: str, **metadata):
    """A config field with its --help text and CLI metadata."""
    if isinstance(default, (list, dict, set)):
        msg = "mutable defaults: use a tuple"
        raise TypeError(msg)
    return field(default=default, metadata={"help": help, **metadata})
