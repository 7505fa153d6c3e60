"""User-facing errors.

A `DshgsError` is printed by the CLI as one line (no traceback): it must name the
file or key that is wrong and say what to do about it.
"""


class DshgsError(Exception):
    """A user-facing error: one line naming the file/key and the fix."""
