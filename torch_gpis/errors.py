"""The exception and warning family of torch_gpis.

Every error a user can trigger with bad input is a subclass of :class:`GPISError` *and* of the
builtin it refines (``ValueError``/``TypeError``/``RuntimeError``), so ``except ValueError`` keeps
working for code that does not know this package.
"""


class GPISError(Exception):
    """Base class of every error raised by torch_gpis."""


class ShapeError(GPISError, ValueError):
    """A tensor has the wrong number of dimensions or mismatched sizes."""


class InputDataError(GPISError, ValueError):
    """A tensor holds invalid values (NaN, inf, negative noise, non-unit normals, ...)."""


class ArgumentTypeError(GPISError, TypeError):
    """An argument has the wrong kind (not a tensor, integers where floats are needed, ...)."""


class DeviceDtypeError(GPISError, TypeError):
    """Tensors that must live together have different devices or dtypes."""


class NotPSDError(GPISError, RuntimeError):
    """A covariance matrix could not be factorised even after the largest allowed jitter."""


class NumericalWarning(RuntimeWarning):
    """Something numerically doubtful happened and was repaired (e.g. jitter was added)."""
