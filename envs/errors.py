"""The one exception type for bad user input; the CLI turns it into one line and exit code 2."""


class InputError(ValueError):
    """Bad input detected where it entered: the message names the field and what is allowed."""
