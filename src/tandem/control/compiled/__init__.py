"""The compiled control tick (numba): fixture rows, objective, QP and checks in kernels.

:class:`~tandem.control.ControllerSettings` ``compiled`` (on where numba is installed) selects
it; the numpy tick stays the reference, and ``tests/test_compiled_tick.py`` holds the two
together. Modules: :mod:`.rows` (the fixtures' kernels), :mod:`.assemble` (the objective),
:mod:`.qp` (DAQP through its C interface), :mod:`.tick` (the workspace and the one kernel of a
tick), :mod:`.problem` (the controller's side), :mod:`.check` (the supervisor's).
"""
