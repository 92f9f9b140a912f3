"""Kinematics of the arm, the continuum manipulator (CDM) and the two combined (7 variables)."""

from tandem.kinematics.arm import UR5, UR5E, UR10, ArmModel, DHParameters, JointLimits, arm_model
from tandem.kinematics.cdm import CDMForm, CDMModel, CDMParameters, default_cdm
from tandem.kinematics.coupled import CoupledKinematics, CoupledState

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
    "DHParameters",
    "JointLimits",
    "arm_model",
    "default_cdm",
]
