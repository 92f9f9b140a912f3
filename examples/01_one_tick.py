"""01 — One control tick with the paper's fixtures.

Features: the coupled UR5 + CDM kinematics, the paper's 46 fixture rows, one QP tick and its
result object (status, step, active fixtures, timing).
"""

import numpy as np

from tandem.control import Controller, paper_fixtures
from tandem.sim.scene import default_scene


def main() -> None:
    scene = default_scene()
    kin = scene.kinematics()
    q = np.array(scene.q_home)
    q[6] = 0.002  # 2 mm of cable pulled
    state = kin.state(q)
    fixtures = paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis)
    controller = Controller(kin, fixtures)
    result = controller.solve(state, np.array([3e-6, 0.0, 0.0]), dt=0.008)  # 3 µm along x
    print(f"status: {result.status.value}")
    print(f"step: {np.array2string(result.dq, precision=3)}")
    print(f"active fixtures: {result.active or 'none'}")
    print(f"tip motion error: {result.objective_residual_m * 1e9:.2f} nm")
    print(f"solve time: {result.solve_time_s * 1e6:.1f} us")


if __name__ == "__main__":
    main()
