"""The one error type the command line prints as a single line (bad input, an unusable machine)."""


class UserError(Exception):
    """An error caused by the user's input or machine; the CLI prints it as one line, no traceback."""
