"""The one exception type for bad user input: the CLI prints its message as one line and exits 2."""


class UserError(Exception):
    """Bad input the user can fix. The message names the problem and the fix, in one line."""
