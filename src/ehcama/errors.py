"""Exceptions shared by the library and the command line."""


class NonFiniteError(RuntimeError):
    """A loss or a parameter became NaN or infinite; training stopped, the last good
    checkpoint is intact."""
