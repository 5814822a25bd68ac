"""The one exception type for problems a user can fix (bad input, bad file, device gone)."""


class ImutoolError(Exception):
    """A user-facing error: the message is one line that names what is wrong and where.

    The CLI prints it as ``imutool: error: <message>`` and exits 1 (no traceback unless ``--debug``).
    """
