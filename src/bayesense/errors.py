"""Typed exceptions of bayesense, in one module.

Every error raised on bad input is a subclass of :class:`BayesenseError`, so a caller (and the
CLI) can catch them all at once; the message always says what was wrong and what was expected.
"""

from __future__ import annotations


class BayesenseError(Exception):
    """Base class of every error bayesense raises on purpose."""


class ShapeError(BayesenseError, ValueError):
    """An array has the wrong number of dimensions or mismatched sizes."""


class NonFiniteError(BayesenseError, ValueError):
    """An array holds NaN or infinite values where finite ones are required."""


class InsufficientDataError(BayesenseError, ValueError):
    """Too few data points (or more inducing points than data) for the requested fit."""


class NotPSDError(BayesenseError, ValueError):
    """A covariance handed in is not symmetric positive (semi-)definite."""


class ModelFileError(BayesenseError, OSError):
    """A model file is missing, truncated, corrupt, of a foreign format or for the wrong experiment."""


class OutOfDomainError(BayesenseError, ValueError):
    """A value (an action, a pressure, a viscosity) lies outside the range the model supports."""


class DataFileError(BayesenseError, ValueError):
    """A user data file (CSV/Parquet) is malformed; the message names the row and column at fault."""


class OutputPathError(BayesenseError, OSError):
    """An output path cannot be written, or holds something bayesense did not write and will not overwrite."""


class ConfigError(BayesenseError, ValueError):
    """An option has an invalid value (unknown method name, steps < 1, ...)."""


class NumericalWarning(UserWarning):
    """Numerics needed a repair (jitter added to a Cholesky, covariance re-symmetrized, ...)."""


class ExtrapolationWarning(UserWarning):
    """A result lies outside the range the model covers (a belief far beyond the trained liquids)."""


class LayoutWarning(UserWarning):
    """An input's layout looks wrong (a transposed array, say); the work went ahead on it as given."""
