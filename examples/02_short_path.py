"""02 — Follow a short path in the simulated surgical setup.

Features: the paper's path-following loop against simulated hardware (UR5, true CDM, optical
tracker), the tracked and true errors, and constraint violations judged on true geometry.
"""

from tandem.kinematics import default_cdm
from tandem.sim.experiment import run_trial
from tandem.sim.paths import paper_path


def main(n_waypoints: int = 10) -> None:
    waypoints = paper_path("paper2", default_cdm())[:n_waypoints]
    result = run_trial("paper2-start", waypoints, seed=0).summary()
    for key in (
        "waypoints_reached",
        "mean_error_mm",
        "true_mean_error_mm",
        "constraint_violations",
    ):
        print(f"{key}: {result[key]}")


if __name__ == "__main__":
    main()
