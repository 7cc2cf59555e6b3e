"""Errors of the models, under the project root :class:`HandleError`."""

from __future__ import annotations

from formats.errors import HandleError


class ModelError(HandleError):
    """A model cannot be trained, loaded or applied as asked."""


class ModelFileError(ModelError):
    """A model, table or parameter file that is missing, malformed or of the wrong kind."""


class NotEnoughDataError(ModelError):
    """Too little data for the step (no windows, no contact, too few presses)."""


class NoContactError(NotEnoughDataError):
    """The tactile pad never touched anything, so there is no press to fit."""


class FitError(ModelError):
    """A least-squares fit with a degenerate design (too few or identical points)."""


class SingularCovarianceError(ModelError):
    """A Gaussian whose covariance stays singular after regularisation."""


class AlignmentError(ModelError):
    """Two streams that cannot be put on one time base (no overlap, unsorted times)."""
