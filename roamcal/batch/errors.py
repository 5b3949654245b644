"""The batch layer's error, and how any exception reads in a summary (one line, its layer)."""

from roamcal.errors import RoamcalError


class BatchError(RoamcalError):
    """The batch as a whole cannot run (no scheduler, output folder unusable), or logs failed."""


def one_line(err: BaseException) -> str:
    """Return an exception's message as one line (its type's name when it has no message)."""
    text = " ".join(str(err).split())
    return text or type(err).__name__


def layer_name(err: RoamcalError) -> str:
    """Return the name of the error's layer class: the RoamcalError subclass it derives from.

    Layers may raise finer classes (an MCAP reader's error is a LogReadError); summaries and
    JUnit name the layer's class, so their ``error_type`` does not change when one is added.
    """
    mro = type(err).__mro__
    return mro[max(mro.index(RoamcalError) - 1, 0)].__name__
