"""Sweeps: grid and random designs of simulated trials over any run setting, on several backends.

``tandem sweep --config SWEEP.toml`` reads a :class:`~tandem.sweep.design.SweepFile`
(:func:`load_sweep`), runs its trials with :func:`run_sweep` on a :class:`Backend` (serial, a
local process pool, or Ray) and writes one record per trial, a table (Parquet and CSV) and an
HTML report into a resumable directory. :func:`run_trial` is one trial, as every backend runs it.
"""

from tandem.sweep.backends import Backend, execute
from tandem.sweep.campaign import SweepOutcome, run_sweep
from tandem.sweep.design import (
    Parameter,
    SeedRange,
    Sweep,
    SweepFile,
    TrialSpec,
    load_sweep,
    plan_sweep,
)
from tandem.sweep.exceptions import BackendUnavailableError, SweepError
from tandem.sweep.results import ResultStore, table_columns, write_tables
from tandem.sweep.runner import TrialStatus, run_trial

__all__ = [
    "Backend",
    "BackendUnavailableError",
    "Parameter",
    "ResultStore",
    "SeedRange",
    "Sweep",
    "SweepError",
    "SweepFile",
    "SweepOutcome",
    "TrialSpec",
    "TrialStatus",
    "execute",
    "load_sweep",
    "plan_sweep",
    "run_sweep",
    "run_trial",
    "table_columns",
    "write_tables",
]
