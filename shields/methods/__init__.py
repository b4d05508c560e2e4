"""The estimation methods of the built-in shield, as objects in a registry (see
:mod:`shields.methods.base` for the contract; one file per method)."""

# isort: off
# The built-ins register in this order, the order in which they are listed (shields.METHODS).
from shields.methods.base import (
    SHIELD_METHODS,
    BarrierTermMethod,
    BatchMethod,
    PrivilegedMethod,
    ShieldError,
    ShieldMethod,
    method_class,
    register,
)
from shields.methods.esor import BatchESOMethod, ESOMethod
from shields.methods.nominal import BatchNominalMethod, NominalMethod
from shields.methods.oracle import BatchOracleMethod, OracleMethod
from shields.methods.dob import DOBMethod
from shields.methods.ar import ARMethod
# isort: on

__all__ = [
    "SHIELD_METHODS",
    "ARMethod",
    "BarrierTermMethod",
    "BatchESOMethod",
    "BatchMethod",
    "BatchNominalMethod",
    "BatchOracleMethod",
    "DOBMethod",
    "ESOMethod",
    "NominalMethod",
    "OracleMethod",
    "PrivilegedMethod",
    "ShieldError",
    "ShieldMethod",
    "method_class",
    "register",
]
