"""The one error type the CLI turns into a one-line message and exit code 2."""


class BenchError(Exception):
    """Bad input or unusable data: shown to the user as one line, exit code 2, no traceback."""
