"""Errors of the registration package.

They derive from the project's :class:`model.errors.RprError` (so the service and the CLIs map
them like every other error, by their stable ``code``) and from :class:`ValueError` (so code that
knows nothing of the project can still catch bad input the usual way).
"""

from __future__ import annotations

from model.errors import RprError


class RegistrationInputError(RprError, ValueError):
    """A cloud or setting registration cannot work with: wrong shape, NaN/inf, too few points."""

    code = "registration_input"
