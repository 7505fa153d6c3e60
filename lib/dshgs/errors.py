"""User-facing errors.

A `DshgsError` is printed by the CLI as one line (no traceback): it must name the
file or key that is wrong and say what to do about it.
"""


class DshgsError(Exception):
    """A user-facing error: one line naming the file/key and the fix.

    Line breaks inside the message (a file name with a newline, a multi-line message of a
    library quoted in it) are escaped, so the message stays one line whatever it quotes."""

    def __init__(self, message: object = "", *args):
        text = str(message)
        if "\n" in text or "\r" in text:
            text = text.replace("\r", "\\r").replace("\n", "\\n")
        super().__init__(text, *args)
