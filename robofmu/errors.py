"""The one exception type the CLI turns into a one-line message and exit code 2."""


class RobofmuError(Exception):
    """Bad input or a failed run, with a message that names the file, field or variable."""
