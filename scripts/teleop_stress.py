"""Random operator scripts on random synthetic lesions: count the runs that cross a fixture.

    .venv/bin/python scripts/teleop_stress.py --trials 10 --seed 1 [--set KEY=VALUE ...]

Each trial writes a script of six segments (2-5 s each, 0.5-2.5 mm/s in a random direction, cup
frame) and runs ``tandem teleop`` on ``synthetic:N`` (N random) with simulated devices. One line
per trial: status, violations by fixture, the true lesion penetration, and the smallest true
margins of the cone, the RCM and the lesion. Exits 1 when any trial had a violation.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np


def _script(rng: np.random.Generator) -> str:
    rows, t = ["t_s,vx_mm_s,vy_mm_s,vz_mm_s"], 0.0
    for _ in range(6):
        v = rng.normal(size=3)
        v *= rng.uniform(0.5, 2.5) / np.linalg.norm(v)
        rows.append(f"{t:.2f},{v[0]:.3f},{v[1]:.3f},{v[2]:.3f}")
        t += rng.uniform(2.0, 5.0)
    rows.append(f"{t:.2f},0,0,0")
    return "\n".join(rows) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=10)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    tandem = str(Path(sys.executable).with_name("tandem"))
    crossed = 0
    with tempfile.TemporaryDirectory() as tmp:
        for trial in range(args.trials):
            lesion = int(rng.integers(0, 1000))
            script = Path(tmp, f"s{trial}.csv")
            script.write_text(_script(rng))
            out = Path(tmp, f"s{trial}.json")
            extra = [a for kv in args.set for a in ("--set", kv)]
            cmd = [tandem, "teleop", "--input", f"script:{script}", "--lesion"]
            cmd += [f"synthetic:{lesion}", "--json", str(out), *extra]
            done = subprocess.run(cmd, capture_output=True, text=True, check=False)
            if not out.exists():
                print(trial, lesion, "error:", done.stderr.strip()[-300:], flush=True)
                crossed += 1
                continue
            d = json.loads(out.read_text())
            m = d["fixture_min_true_margin"]
            kinds = {k: v for k, v in d["violation_kinds"].items() if v}
            crossed += d["constraint_violations"] > 0
            print(
                f"{trial} synthetic:{lesion} {d['status']} violations {d['constraint_violations']} "
                f"{kinds or ''} penetration {d['lesion_max_penetration_mm']:.3f} mm, "
                f"min true margins: cone {m.get('axis_cone_deg', float('nan')):.4f} deg, "
                f"rcm {m.get('rcm_mm', float('nan')):.3f} mm, "
                f"lesion {m.get('lesion_mm', float('nan')):.3f} mm, "
                f"contact ticks {d['lesion_contact_ticks']}",
                flush=True,
            )
    print(f"{crossed} of {args.trials} trials crossed a fixture")
    return 1 if crossed else 0


if __name__ == "__main__":
    raise SystemExit(main())
