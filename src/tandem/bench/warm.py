"""``python -m tandem.bench.warm``: compile every numba kernel once, into numba's on-disk cache.

The compiled kernels are compiled on their first call on a machine (seconds) and loaded from
the cache afterwards (:mod:`tandem.kinematics.jit`). ``make`` runs this right after installing,
so that the first ``make demo`` times the simulation, not the compiler. It runs what a user
runs, briefly, so that every kernel a run uses is compiled: one trial of ``paper2`` (the tick,
the supervisor's check, the simulator's kernels) and a two-second teleoperation inside the
synthetic lesion (the lesion's kernels). Nothing is written outside a temporary folder.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from tandem.kinematics.jit import NUMBA_AVAILABLE


def main() -> None:
    """Run the two short runs and print how long the compile took."""
    if not NUMBA_AVAILABLE:
        print("numba is not installed: nothing to compile (the reference tick runs)")
        return
    from rich.console import Console

    from tandem.cli.main import main as tandem

    quiet = Console(quiet=True)  # the runs' own output is not wanted
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        script = Path(tmp) / "warm.csv"
        script.write_text("t_s,vx_mm_s,vy_mm_s,vz_mm_s\n0,1.0,0,0\n2,0,0,0\n")
        codes = [
            tandem(["experiment", "--path", "paper2", "--jobs", "1", "--no-figures"], quiet),
            tandem(["teleop", "--input", f"script:{script}", "--lesion", "synthetic"], quiet),
        ]
    print(
        f"compiled tandem's kernels in {time.perf_counter() - start:.1f} s "
        f"(cached for every later run; exit codes {codes})"
    )


if __name__ == "__main__":
    main()
