"""tandem: concurrent constrained control of a UR5 arm and a continuum manipulator.

Quick use::

    import tandem
    arm = tandem.UR5()
    T_base_flange = arm.forward([0, -1.57, 1.57, -1.57, -1.57, 0])
"""

from tandem.errors import InvalidInputError, TandemError, UnknownNameError
from tandem.kinematics import (
    UR5,
    UR5E,
    UR10,
    ArmModel,
    CDMForm,
    CDMModel,
    CDMParameters,
    CoupledKinematics,
    CoupledState,
    arm_model,
    default_cdm,
)

__version__ = "0.1.0"

__all__ = [
    "UR5",
    "UR5E",
    "UR10",
    "ArmModel",
    "CDMForm",
    "CDMModel",
    "CDMParameters",
    "CoupledKinematics",
    "CoupledState",
    "InvalidInputError",
    "TandemError",
    "UnknownNameError",
    "__version__",
    "arm_model",
    "default_cdm",
]
