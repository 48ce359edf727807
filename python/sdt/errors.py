"""The errors a user can cause; the ``sdt`` command prints them as one line and exits 2.

Library code raises these (or ``OSError`` for missing and unwritable files); nothing
else is caught by :func:`sdt.cli.main`, so a bug still shows its traceback.
"""


class UserError(Exception):
    """A mistake of the user (a bad name, file or combination of options)."""


class DatasetError(UserError, ValueError):
    """A dataset file or array that does not have the documented format."""


class CheckpointError(UserError, ValueError):
    """A file that is not a checkpoint written by ``sdt train``."""
