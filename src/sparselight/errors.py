"""What a user's bad input raises (one line, naming the file or argument and the problem), and solver warnings."""


class InputError(ValueError):
    """Bad user input (file, image, scene, parameter).

    The command line prints ``sparselight: error: <message>`` and exits with status 2, without a
    traceback. Library callers get an ordinary ``ValueError`` subclass.
    """


class ConvergenceWarning(UserWarning):
    """A solve that stopped short of its tolerance but close enough to return its result.

    The message gives the measured criterion and the tolerance; the result also records it (e.g.
    ``Lighting.params``). Emitted with `warnings.warn`, so ``warnings.simplefilter("error",
    ConvergenceWarning)`` turns it into an exception.
    """
