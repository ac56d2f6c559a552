"""The project's one exception type for user errors."""


class InputError(ValueError):
    """A bad file, parameter or metadata item given by the user.

    The message names what to fix: the file, the key or the command-line
    flag. The CLI prints an ``InputError`` as one line and exits non-zero;
    any other exception keeps its traceback. Subclasses ``ValueError`` so
    callers that catch ``ValueError`` keep working.
    """
