"""The one exception type a user of the package can cause."""


class SurrogateHopError(ValueError):
    """Bad input from the user: a terrain, a file, an option or an argument.

    The message says what was wrong and, where it can, what to do instead.
    The command line prints it on one line and exits with status 2.
    """
