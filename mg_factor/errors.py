"""Exceptions raised for bad input. Each message names the offending file/view/field."""


class MGFactorError(Exception):
    """Base class: an error a user can act on (shown as one line by the CLI)."""


class InputError(MGFactorError, ValueError):
    """Input data is malformed: wrong shape, NaN, non-positive depth, non-rigid pose, missing file."""


class DegenerateError(MGFactorError):
    """Input is well-formed but geometrically unusable (no correspondences, zero baseline, ...)."""
