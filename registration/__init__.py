"""Rigid 6-DoF registration of two LiDAR clouds for any relative rotation.

Used to verify place-recognition candidates: ``prepare_for_registration`` computes a cloud's
features once (storable as compact arrays), ``register`` estimates and scores the transform,
``verify_candidates`` does it for a query against several stored candidates.
"""

from registration.errors import RegistrationInputError
from registration.features import RegCloud, prepare_for_registration
from registration.verify import (
    RegistrationConfig,
    RegistrationResult,
    agreeing_support,
    limit_blas_threads,
    pose_agreement,
    pose_error,
    prepare,
    register,
    support,
    support_order,
    verify_candidates,
)

__all__ = [
    "RegCloud",
    "RegistrationConfig",
    "RegistrationInputError",
    "RegistrationResult",
    "agreeing_support",
    "limit_blas_threads",
    "pose_agreement",
    "pose_error",
    "prepare",
    "prepare_for_registration",
    "register",
    "support",
    "support_order",
    "verify_candidates",
]
