"""tandem: concurrent constrained control of a UR5 arm and a continuum manipulator.

Quick use::

    import tandem
    arm = tandem.UR5()
    T_base_flange = arm.forward([0, -1.57, 1.57, -1.57, -1.57, 0])

The names below are imported on first use (PEP 562), so that ``import tandem`` alone costs
nothing: the ``tandem`` command's launcher (:mod:`tandem.cli.launch`) can then catch a Ctrl-C
from the very start.
"""

from __future__ import annotations

from importlib import import_module

TYPE_CHECKING = False  # typing.TYPE_CHECKING, without importing typing (10 ms)
if TYPE_CHECKING:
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


def __getattr__(name: str) -> object:
    home = _HOMES.get(name)  # (defined below, with __all__)
    if home is None:
        raise AttributeError(f"module 'tandem' has no attribute {name!r}")
    value = getattr(import_module(home), name)
    globals()[name] = value  # found once
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_HOMES])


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

#: Each public name, by the module that defines it (the errors in tandem.errors).
_HOMES = {
    name: "tandem.errors" if name.endswith("Error") else "tandem.kinematics"
    for name in __all__
    if name != "__version__"
}
