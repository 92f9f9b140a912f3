"""Calibration data sets made in the simulated setup, measured as the real tracker would.

Assumptions (docs/simulator.md):

* The tracker reports a tool's pose with Gaussian noise: ``noise_rms_m`` 3-D RMS on the position
  (the paper's 0.35 mm) and ``rotation_noise_rms_rad`` 3-D RMS on the orientation (0.05°, a
  large-baseline marker array).
* The robot reports its flange pose with a small error (UR5 precision 0.1 mm, paper §II-A).
* The digitizer's 5 mm ball sits in the screw hole; its centre is ``p_RCM``.
* The hand-eye jig sits in the CDM channel: its origin at the tip of the straight CDM, its axes
  those of the CDM base (``T_flange_jig = T_flange_cdmbase · Tz(L)``).
* Free bending: the calibrated CDM (no manufacturing difference) is bent by pulling the cable
  from 0 to 5 mm (one loading sweep, as a free-bending characterisation is run); the tip marker
  is tracked in the CDM base frame. The unloading branch of the play is therefore not in the
  fit: it is part of the model error the controller meets.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tandem.kinematics.transforms import invert, make_transform, scipy_rotation
from tandem.sim.scene import Scene
from tandem.sim.truth_cdm import TruthCDM, TruthCDMParameters

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class CalibrationDataParameters:
    """Sizes and noise of the simulated calibration runs."""

    noise_rms_m: float = 0.00035
    rotation_noise_rms_rad: float = float(np.deg2rad(0.05))
    pivot_poses: int = 20
    pivot_spread_rad: float = float(np.deg2rad(30.0))
    digitizer_tip_m: tuple[float, float, float] = (0.0, 0.0, -0.160)
    handeye_poses: int = 15
    handeye_rotation_rad: float = float(np.deg2rad(40.0))
    handeye_translation_m: float = 0.06
    robot_error_m: float = 0.0001
    robot_error_rad: float = float(np.deg2rad(0.01))
    cdm_samples: int = 80
    cdm_cable_max_m: float = 0.005
    cdm_noise_rms_m: float = 0.00035


def tracked_pose(
    T_ref_tool: FloatArray, p: CalibrationDataParameters, rng: np.random.Generator
) -> FloatArray:
    """The tracker's noisy report of a tool pose."""
    w = rng.normal(scale=p.rotation_noise_rms_rad / np.sqrt(3.0), size=3)
    R = T_ref_tool[:3, :3] @ scipy_rotation().from_rotvec(w).as_matrix()
    t = T_ref_tool[:3, 3] + rng.normal(scale=p.noise_rms_m / np.sqrt(3.0), size=3)
    return make_transform(R, t)


def _random_rotation(max_angle: float, rng: np.random.Generator) -> FloatArray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return np.asarray(
        scipy_rotation().from_rotvec(axis * rng.uniform(-max_angle, max_angle)).as_matrix()
    )


def pivot_poses(
    scene: Scene, rng: np.random.Generator, p: CalibrationDataParameters | None = None
) -> FloatArray:
    """(N, 4, 4) tracked digitizer poses ``T_ref_digitizer`` pivoting about ``p_RCM``."""
    p = p or CalibrationDataParameters()
    T_ref_base = invert(scene.T_base_ref)
    pivot_ref = T_ref_base[:3, :3] @ scene.p_rcm + T_ref_base[:3, 3]
    # Handle out of the cup: tool z against the entry axis, so the tip offset (−z) points in.
    axis_ref = T_ref_base[:3, :3] @ scene.entry_axis
    z = -axis_ref
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    R0 = np.column_stack([x, np.cross(z, x), z])
    tip = np.array(p.digitizer_tip_m)
    out = []
    for _ in range(p.pivot_poses):
        R = _random_rotation(p.pivot_spread_rad, rng) @ R0
        out.append(tracked_pose(make_transform(R, pivot_ref - R @ tip), p, rng))
    return np.array(out)


def handeye_poses(
    scene: Scene, rng: np.random.Generator, p: CalibrationDataParameters | None = None
) -> tuple[FloatArray, FloatArray]:
    """Robot-reported ``T_base_flange`` and tracked ``T_ref_jig`` for N poses around home."""
    p = p or CalibrationDataParameters()
    kin = scene.kinematics()
    T_home = kin.arm.forward(scene.q_home[:6])
    T_flange_jig = scene.T_flange_cdmbase @ make_transform(
        np.eye(3), [0.0, 0.0, kin.cdm.params.length_m]
    )
    T_ref_base = invert(scene.T_base_ref)
    flange, jig = [], []
    for _ in range(p.handeye_poses):
        R = T_home[:3, :3] @ _random_rotation(p.handeye_rotation_rad, rng)
        t = T_home[:3, 3] + rng.uniform(-p.handeye_translation_m, p.handeye_translation_m, 3)
        true = make_transform(R, t)
        err = make_transform(
            _random_rotation(p.robot_error_rad, rng),
            rng.normal(scale=p.robot_error_m / np.sqrt(3), size=3),
        )
        flange.append(true @ err)  # what the robot reports
        jig.append(tracked_pose(T_ref_base @ true @ T_flange_jig, p, rng))
    return np.array(flange), np.array(jig)


def cdm_samples(
    rng: np.random.Generator,
    truth: TruthCDMParameters | None = None,
    p: CalibrationDataParameters | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Free-bending samples of the calibrated CDM: motor cable [m] and tracked tip (CDM base)."""
    p = p or CalibrationDataParameters()
    base = truth or TruthCDMParameters()
    cdm = TruthCDM(TruthCDMParameters(**{**base.__dict__, "manufacturing": 0.0}))
    sweep = np.linspace(0.0, p.cdm_cable_max_m, p.cdm_samples)
    cdm.reset(0.0)
    tips = []
    for l in sweep:
        cdm.actuate(float(l))
        tips.append(cdm.tip() + rng.normal(scale=p.cdm_noise_rms_m / np.sqrt(3.0), size=3))
    return sweep, np.array(tips)
