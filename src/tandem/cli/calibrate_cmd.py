"""``tandem calibrate pivot|handeye|cdm|simulate``."""

from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table


def add_parser(sub: Any) -> None:
    """Register ``calibrate`` and its subcommands."""
    cal = sub.add_parser("calibrate", help="pivot, hand-eye and CDM calibration from CSV files")
    csub = cal.add_subparsers(dest="what", metavar="WHAT", required=True)

    pv = csub.add_parser("pivot", help="pivot calibration of a tracked tool (p_RCM)")
    pv.add_argument("--poses", required=True, help="poses CSV qw,qx,qy,qz,x_mm,y_mm,z_mm")
    pv.add_argument(
        "--method", default="aos", help="aos | two-step | sphere | ransac (default: aos)"
    )
    pv.add_argument("--json", dest="json_file", help="write the result as JSON")

    he = csub.add_parser("handeye", help="hand-eye + robot-world calibration (F_Base and F_TR)")
    he.add_argument("--robot", required=True, help="robot flange poses CSV (T_base_flange)")
    he.add_argument("--tracker", required=True, help="tracked jig poses CSV (T_ref_jig), same rows")
    he.add_argument(
        "--method",
        default="shah",
        help="OpenCV start: shah | li (robot-world) | tsai | park | horaud | andreff | daniilidis",
    )
    he.add_argument("--no-refine", action="store_true", help="keep OpenCV's closed-form result")
    he.add_argument("--json", dest="json_file", help="write the result as JSON")

    cd = csub.add_parser("cdm", help="fit the CDM model to free-bending samples")
    cd.add_argument("--samples", required=True, help="samples CSV cable_mm,x_mm,y_mm,z_mm")
    cd.add_argument("--out", required=True, help="CDM parameter file to write (JSON)")
    cd.add_argument("--json", dest="json_file", help="write the fit summary as JSON")

    sm = csub.add_parser("simulate", help="write the simulated setup's calibration data sets")
    sm.add_argument("--out", required=True, help="directory for the CSV files and the truth")
    sm.add_argument("--seed", type=int, default=0)


def _matrix_mm(T: np.ndarray) -> list[list[float]]:
    out = np.array(T, dtype=float)
    out[:3, 3] *= 1000.0
    return [[float(v) for v in row] for row in out]


def _write(json_file: str | None, record: dict[str, Any], console: Console) -> None:
    if json_file:
        Path(json_file).write_text(json.dumps(record, indent=2) + "\n")
        console.print(f"wrote {json_file}")


def _summary(console: Console, title: str, rows: list[tuple[str, str]]) -> None:
    t = Table(title=title)
    t.add_column("")
    t.add_column("value", justify="right")
    for k, v in rows:
        t.add_row(k, v)
    console.print(t)


def run_calibrate_command(args: argparse.Namespace, console: Console) -> int:
    """Dispatch to the calibration."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        code = _run(args, console)
    for w in caught:
        console.print(f"[yellow]warning:[/] {w.message}")
    return code


def _run(args: argparse.Namespace, console: Console) -> int:
    from tandem.calibration import (
        HandEyeMethod,
        PivotMethod,
        fit_cdm,
        hand_eye,
        pivot_calibration,
        read_poses_csv,
    )
    from tandem.calibration.cdm_fit import read_samples_csv

    if args.what == "pivot":
        T, _ = read_poses_csv(args.poses)
        r = pivot_calibration(T, PivotMethod.parse(args.method))
        record = {
            "pivot_point_mm": (r.pivot_point * 1e3).tolist(),
            "tip_offset_mm": (r.tip_offset * 1e3).tolist(),
            "rms_mm": r.rms_m * 1e3,
            "method": r.method.value,
            "poses_used": r.n_poses,
        }
        _summary(
            console,
            f"Pivot calibration ({r.method.value}, {r.n_poses} poses)",
            [
                ("pivot point (mm)", ", ".join(f"{v:.3f}" for v in record["pivot_point_mm"])),
                ("tip offset (mm)", ", ".join(f"{v:.3f}" for v in record["tip_offset_mm"])),
                ("RMS residual (mm)", f"{record['rms_mm']:.3f}"),
            ],
        )
    elif args.what == "handeye":
        A, _ = read_poses_csv(args.robot)
        B, _ = read_poses_csv(args.tracker)
        he = hand_eye(A, B, HandEyeMethod.parse(args.method), refine=not args.no_refine)
        record = {
            "T_flange_jig": _matrix_mm(he.T_flange_jig),
            "T_tracker_base": _matrix_mm(he.T_ref_base),
            "rms_mm": he.rms_m * 1e3,
            "rms_deg": float(np.rad2deg(he.rms_rad)),
            "method": he.method.value,
            "refined": he.refined,
            "poses_used": he.n_poses,
        }
        _summary(
            console,
            f"Hand-eye calibration ({he.method.value}{', refined' if he.refined else ''}, {he.n_poses} poses)",
            [
                (
                    "F_Base translation (mm)",
                    ", ".join(f"{v:.3f}" for v in he.T_flange_jig[:3, 3] * 1e3),
                ),
                (
                    "F_TR translation (mm)",
                    ", ".join(f"{v:.3f}" for v in he.T_ref_base[:3, 3] * 1e3),
                ),
                ("RMS residual (mm)", f"{record['rms_mm']:.3f}"),
                ("RMS residual (deg)", f"{record['rms_deg']:.4f}"),
            ],
        )
    elif args.what == "cdm":
        cable, tips = read_samples_csv(args.samples)
        fit = fit_cdm(cable, tips)
        fit.params.save(args.out)
        record = {
            "degree": fit.degree,
            "form": fit.params.form.value,
            "rms_mm": fit.rms_m * 1e3,
            "max_mm": fit.max_m * 1e3,
            "cv_rms_mm": fit.cv_rms_m * 1e3,
            "bend_plane_deg": float(np.rad2deg(fit.bend_plane_rad)),
            "samples": fit.n_samples,
            "params_file": str(args.out),
        }
        _summary(
            console,
            f"CDM fit ({fit.n_samples} samples)",
            [
                ("Bernstein degree (cross-validated)", str(fit.degree)),
                ("RMS residual (mm)", f"{record['rms_mm']:.3f}"),
                ("max residual (mm)", f"{record['max_mm']:.3f}"),
                ("bending plane from x (deg)", f"{record['bend_plane_deg']:.2f}"),
            ],
        )
        console.print(f"wrote {args.out}")
    else:
        return _simulate(args, console)
    _write(args.json_file, record, console)
    return 0


def _simulate(args: argparse.Namespace, console: Console) -> int:
    from tandem.calibration import write_poses_csv
    from tandem.calibration.cdm_fit import write_samples_csv
    from tandem.kinematics.transforms import invert, make_transform
    from tandem.sim.calibration_data import cdm_samples, handeye_poses, pivot_poses
    from tandem.sim.scene import default_scene

    scene = default_scene()
    rng = np.random.default_rng(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    flange, jig = handeye_poses(scene, rng)
    write_poses_csv(out / "flange_poses.csv", flange)
    write_poses_csv(out / "jig_poses.csv", jig)
    write_poses_csv(out / "pivot_poses.csv", pivot_poses(scene, rng))
    cable, tips = cdm_samples(rng)
    write_samples_csv(out / "cdm_samples.csv", cable, tips)
    T_ref_base = invert(scene.T_base_ref)
    truth = {
        "T_flange_jig": _matrix_mm(
            scene.T_flange_cdmbase @ make_transform(np.eye(3), [0, 0, 0.035])
        ),
        "T_tracker_base": _matrix_mm(T_ref_base),
        "pivot_point_mm": ((T_ref_base[:3, :3] @ scene.p_rcm + T_ref_base[:3, 3]) * 1e3).tolist(),
    }
    (out / "truth.json").write_text(json.dumps(truth, indent=2) + "\n")
    for name in (
        "flange_poses.csv",
        "jig_poses.csv",
        "pivot_poses.csv",
        "cdm_samples.csv",
        "truth.json",
    ):
        console.print(f"wrote {out / name}")
    return 0
