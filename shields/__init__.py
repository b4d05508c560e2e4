"""ESOR-QP safety shields: extended state observers, their error bounds and robust CBF-QPs."""

from shields.bounds import (
    ESOErrorBounds,
    ESOErrorSchedule,
    ESOGains,
    StateErrorGains,
    best_bandwidth,
    cbf_margin,
    discrete_error_bounds,
    disturbance_error_bound,
    disturbance_error_bound_continuous,
    eso_error_bounds,
    eso_error_schedule,
    eso_gains,
    p_sequence,
    state_derivative_bound,
    state_error_gains,
)
from shields.certificate import Certificate, Check, UncertifiedError, UncertifiedWarning
from shields.core import METHODS, PRIVILEGED_METHODS, Shield, ShieldError
from shields.factory import make_shield
from shields.observers import (
    CBFDisturbanceObserver,
    ContinuousESO,
    DiscreteESO,
    PiecewiseConstantEstimator,
)
from shields.wrappers import SafetyShield, ShieldedPolicy

__all__ = [
    "METHODS",
    "PRIVILEGED_METHODS",
    "CBFDisturbanceObserver",
    "Certificate",
    "Check",
    "ContinuousESO",
    "DiscreteESO",
    "ESOErrorBounds",
    "ESOErrorSchedule",
    "ESOGains",
    "PiecewiseConstantEstimator",
    "SafetyShield",
    "Shield",
    "ShieldError",
    "ShieldedPolicy",
    "StateErrorGains",
    "UncertifiedError",
    "UncertifiedWarning",
    "best_bandwidth",
    "cbf_margin",
    "discrete_error_bounds",
    "disturbance_error_bound",
    "disturbance_error_bound_continuous",
    "eso_error_bounds",
    "eso_error_schedule",
    "eso_gains",
    "make_shield",
    "p_sequence",
    "state_derivative_bound",
    "state_error_gains",
]
