"""``tandem calibrate pivot|handeye|cdm|simulate``."""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

from tandem.cli.common import (
    non_negative_int,
    output_dir,
    output_file,
    refuse_force_alone,
    warnings_shown,
)
from tandem.errors import InvalidInputError

EXIT_STATUS = (
    "Exit status: 0 done; 2 bad input (the message names the file, the line and what is "
    "allowed; nothing is written). Warnings (skipped rows, a poor fit) go to stderr, before the "
    "result."
)


#: calibration.handeye.MIN_POSES and calibration.uncertainty.MIN_HANDEYE_POSES, for the help
#: (importing the calibration package would slow every command's start; a test keeps them equal).
HANDEYE_LEAST, RUN_LEAST = 3, 4


def add_parser(sub: Any) -> None:
    """Register ``calibrate`` and its subcommands."""
    cal = sub.add_parser(
        "calibrate",
        help="pivot, hand-eye and CDM calibration from CSV files",
        description="The calibrations of paper §IV from tracker, robot and bending data in CSV "
        "files (millimetres; poses as qw,qx,qy,qz,x_mm,y_mm,z_mm, a row of nan where the tool "
        f"was not visible). {EXIT_STATUS}",
    )
    csub = cal.add_subparsers(dest="what", metavar="WHAT", required=True)

    pv = csub.add_parser(
        "pivot",
        help="pivot calibration of a tracked tool (p_RCM)",
        description="Pivot calibration: the digitizer's ball is seated in the screw hole and the "
        "tool pivoted about it. Gives the pivot point in the tracker frame, which is p_RCM, the "
        "origin of the cup frame (the centre of the screw hole; the cup frame's z is the entry "
        "axis into the cup), and the tip offset in the tool frame. At least 3 poses (4 for "
        "sphere), rotated about at least two different axes; a run's fixtures, tightened by "
        "the result's uncertainty, need at least 6 (16 for sphere, whose fit has one residual "
        "per pose); an RMS residual above 1 mm is warned about as a bad fit, one above 5 mm "
        "refused (no file is written). "
        f"{EXIT_STATUS}",
    )
    pv.add_argument(
        "--poses", required=True, metavar="FILE", help="poses CSV qw,qx,qy,qz,x_mm,y_mm,z_mm"
    )
    pv.add_argument(
        "--method",
        default="aos",
        help="aos (algebraic one-step) | two-step | sphere (fit of the tool origins) | ransac "
        "(one-step inside RANSAC, for outliers) (default: aos)",
    )
    pv.add_argument(
        "--json", dest="json_file", metavar="FILE", help="write the result as JSON to this file"
    )
    _add_force(pv)

    he = csub.add_parser(
        "handeye",
        help="hand-eye + robot-world calibration (F_Base and F_TR)",
        description="Hand-eye and robot-world calibration from one run: a jig seated in the CDM "
        "channel is tracked while the robot moves through poses rotated about at least two "
        "different axes. Row i of the robot file pairs with row i of the tracker file: at "
        f"least {HANDEYE_LEAST} visible pairs, {RUN_LEAST} for a run to tighten its fixtures by the "
        "calibration's uncertainty (more give a tighter one). Gives T_flange_jig (the jig in the "
        "flange frame, from which F_Base = T_flange_cdmbase follows) and T_ref_base (the robot's "
        "base in the tracker's reference frame: the inverse of F_TR = T_base_ref; the file's key "
        "T_tracker_base), translations in mm. An RMS residual above 2 mm or 1 deg is warned about as "
        "a bad fit, one above 5 mm or 5 deg refused (no file is written; where a file read with "
        f"its quaternions' scalar last fits, the refusal says so). {EXIT_STATUS}",
    )
    he.add_argument(
        "--robot",
        required=True,
        metavar="FILE",
        help="robot flange poses CSV (T_base_flange)",
    )
    he.add_argument(
        "--tracker",
        required=True,
        metavar="FILE",
        help="tracked jig poses CSV (T_ref_jig), same rows",
    )
    he.add_argument(
        "--method",
        default="shah",
        help="OpenCV's closed-form start: shah | li (robot-world) | tsai | park | horaud | "
        "andreff | daniilidis (hand-eye) (default: shah)",
    )
    he.add_argument(
        "--no-refine",
        action="store_true",
        help="keep OpenCV's closed-form result (default: refine by least squares over all poses)",
    )
    he.add_argument(
        "--json", dest="json_file", metavar="FILE", help="write the result as JSON to this file"
    )
    _add_force(he)

    cd = csub.add_parser(
        "cdm",
        help="fit the CDM model to free-bending samples",
        description="Fit the CDM model (paper §II-B) to free-bending samples: the cable length "
        "pulled from the straight CDM (cable_mm >= 0) and the tracked tip in the CDM base frame. "
        "Writes the parameter file that a run configuration's calibration can load. At least 12 "
        f"samples over a range of cable lengths. {EXIT_STATUS}",
    )
    cd.add_argument(
        "--samples", required=True, metavar="FILE", help="samples CSV cable_mm,x_mm,y_mm,z_mm"
    )
    cd.add_argument(
        "--out", required=True, metavar="FILE", help="CDM parameter file to write (JSON)"
    )
    cd.add_argument(
        "--json",
        dest="json_file",
        metavar="FILE",
        help="write the fit summary as JSON to this file",
    )
    _add_force(cd)

    sm = csub.add_parser(
        "simulate",
        help="write the simulated setup's calibration data sets",
        description="Write the data sets the simulated setup would give (hand-eye poses, pivot "
        "poses, free-bending samples, as CSV) and their truth (truth.json), to try the other "
        f"calibrate commands on. {EXIT_STATUS}",
    )
    sm.add_argument(
        "--out",
        required=True,
        metavar="DIR",
        help="a new or empty directory for the CSV files and truth.json",
    )
    sm.add_argument(
        "--seed",
        type=non_negative_int,
        default=0,
        help="seed of the simulated noise, an integer >= 0 (default: 0)",
    )


def _add_force(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--force",
        action="store_true",
        help="overwrite output files that exist already (default: refuse, nothing is computed)",
    )


def _matrix_mm(T: np.ndarray) -> list[list[float]]:
    out = np.array(T, dtype=float)
    out[:3, 3] *= 1000.0
    return [[float(v) for v in row] for row in out]


def _write(json_file: Path | None, record: dict[str, Any], console: Console) -> None:
    if json_file is not None:
        from tandem.io.runlog import json_text

        json_file.write_text(json_text(record))
        console.print(f"wrote {json_file}")


def _summary(console: Console, title: str, rows: list[tuple[str, str]]) -> None:
    t = Table(title=title)
    t.add_column("")
    t.add_column("value", justify="right")
    for k, v in rows:
        t.add_row(k, v)
    console.print(t)


def run_calibrate_command(
    args: argparse.Namespace, console: Console, err: Console | None = None
) -> int:
    """Dispatch to the calibration; warnings go to ``err`` (stderr) as they are raised."""
    with warnings_shown(err or Console(stderr=True), every=True):
        return _run(args, console)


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
    from tandem.calibration.exceptions import GrossFitError
    from tandem.calibration.pivot import warn_if_ill_conditioned
    from tandem.calibration.uncertainty import handeye_covariance, pivot_covariance

    if args.what == "simulate":
        return _simulate(args, console)
    # Every output path is checked before any input is read or anything is computed.
    reads = {
        "pivot": {"--poses": getattr(args, "poses", None)},
        "handeye": {
            "--robot": getattr(args, "robot", None),
            "--tracker": getattr(args, "tracker", None),
        },
        "cdm": {"--samples": getattr(args, "samples", None)},
    }[args.what]
    outputs = {"json": args.json_file, **({"out": args.out} if args.what == "cdm" else {})}
    refuse_force_alone(args.force, **outputs)
    json_file = output_file(args.json_file, "--json", force=args.force, reads=reads)
    params_file = (
        output_file(args.out, "--out", force=args.force, reads=reads)
        if args.what == "cdm"
        else None
    )
    if (
        params_file is not None
        and json_file is not None
        and json_file.resolve() == params_file.resolve()
    ):
        raise InvalidInputError(
            f"--json {args.json_file} is the --out parameter file; give the summary another name"
        )
    if args.what == "pivot":
        pivot_method = PivotMethod.parse(args.method)
        T, visible = read_poses_csv(args.poses)
        try:
            r = pivot_calibration(T, pivot_method)
        except GrossFitError as exc:
            _diagnose_order(
                exc, {"--poses": T}, lambda P: pivot_calibration(P[0], pivot_method).rms_m
            )
            raise
        cov = pivot_covariance(T[visible][r.inliers], r.tip_offset, r.pivot_point, r.method)
        sd = warn_if_ill_conditioned(T[visible][r.inliers], cov, r.method)
        record = {
            "pivot_point_mm": (r.pivot_point * 1e3).tolist(),
            "tip_offset_mm": (r.tip_offset * 1e3).tolist(),
            "rms_mm": r.rms_m * 1e3,
            "method": r.method.value,
            "poses_used": r.n_poses,
            "pivot_covariance_mm2": (cov * 1e6).tolist(),  # tightens the fixtures built from it
        }
        _summary(
            console,
            f"Pivot calibration ({r.method.value}, {r.n_poses} poses)",
            [
                ("pivot point (mm)", ", ".join(f"{v:.3f}" for v in record["pivot_point_mm"])),
                ("tip offset (mm)", ", ".join(f"{v:.3f}" for v in record["tip_offset_mm"])),
                ("RMS residual (mm)", f"{record['rms_mm']:.3f}"),
                ("pivot point 1σ, worst direction (mm)", f"{sd * 1e3:.3f}"),
                *(
                    [("left out as outliers (the file's poses from 1)", _outliers(visible, r))]
                    if r.method is PivotMethod.RANSAC
                    else []
                ),
            ],
        )
    elif args.what == "handeye":
        handeye_method = HandEyeMethod.parse(args.method)
        A, _ = read_poses_csv(args.robot, tracked=False)
        B, _ = read_poses_csv(args.tracker)
        try:
            he = hand_eye(A, B, handeye_method, refine=not args.no_refine)
        except GrossFitError as exc:
            _diagnose_order(
                exc,
                {"--robot": A, "--tracker": B},
                lambda P: hand_eye(P[0], P[1], handeye_method, refine=not args.no_refine).rms_m,
            )
            raise
        cov = handeye_covariance(A, B, he.T_flange_jig, he.T_ref_base)
        record = {
            "T_flange_jig": _matrix_mm(he.T_flange_jig),
            "T_tracker_base": _matrix_mm(he.T_ref_base),
            "rms_mm": he.rms_m * 1e3,
            "rms_deg": float(np.rad2deg(he.rms_rad)),
            "method": he.method.value,
            "refined": he.refined,
            "poses_used": he.n_poses,
            # (12, 12): perturbations of T_flange_jig then T_tracker_base, each (rotation [rad],
            # translation [m]): SI, as tandem.calibration.uncertainty propagates it.
            "covariance_rad_m": cov.tolist(),
        }
        _summary(
            console,
            f"Hand-eye calibration ({he.method.value}{', refined' if he.refined else ''}, {he.n_poses} poses)",
            [
                (
                    "T_flange_jig translation (mm)",
                    ", ".join(f"{v:.3f}" for v in he.T_flange_jig[:3, 3] * 1e3),
                ),
                (
                    "T_ref_base translation (mm; F_TR inverted)",
                    ", ".join(f"{v:.3f}" for v in he.T_ref_base[:3, 3] * 1e3),
                ),
                ("RMS residual (mm)", f"{record['rms_mm']:.3f}"),
                ("RMS residual (deg)", f"{record['rms_deg']:.4f}"),
            ],
        )
    elif args.what == "cdm":
        assert params_file is not None
        cable, tips = read_samples_csv(args.samples)
        fit = fit_cdm(cable, tips)
        fit.params.save(params_file)
        record = {
            "degree": fit.degree,
            "form": fit.params.form.value,
            "rms_mm": fit.rms_m * 1e3,
            "max_mm": fit.max_m * 1e3,
            "cv_rms_mm": fit.cv_rms_m * 1e3,
            "bend_plane_deg": float(np.rad2deg(fit.bend_plane_rad)),
            "samples": fit.n_samples,
            "params_file": str(params_file),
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
        console.print(f"wrote {params_file}")
    _write(json_file, record, console)
    return 0


def _simulate(args: argparse.Namespace, console: Console) -> int:
    from tandem.calibration import write_poses_csv
    from tandem.calibration.cdm_fit import write_samples_csv
    from tandem.kinematics.transforms import invert, make_transform
    from tandem.sim.calibration_data import cdm_samples, handeye_poses, pivot_poses
    from tandem.sim.scene import default_scene

    out = output_dir(args.out, "--out")
    assert out is not None
    scene = default_scene()
    rng = np.random.default_rng(args.seed)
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
        # What planning gives a lab (calibration.entry_axis_ref): the entry axis, into the cup,
        # in the tracker's reference frame.
        "entry_axis_ref": (T_ref_base[:3, :3] @ scene.entry_axis).tolist(),
        # ... and the cup's x direction (calibration.cup_x_axis_ref): without it the cup frame's
        # x follows the reference frame's, and a path in the cup frame turns about the axis.
        "cup_x_axis_ref": (T_ref_base[:3, :3] @ scene.T_base_cup[:3, 0]).tolist(),
    }
    from tandem.io.runlog import json_text

    (out / "truth.json").write_text(json_text(truth))
    for name in (
        "flange_poses.csv",
        "jig_poses.csv",
        "pivot_poses.csv",
        "cdm_samples.csv",
        "truth.json",
    ):
        console.print(f"wrote {out / name}")
    return 0


def _scalar_last(T: np.ndarray) -> np.ndarray:
    """The poses as they are if the file's four quaternion columns were qx,qy,qz,qw."""
    from scipy.spatial.transform import Rotation

    out = T.copy()
    ok = np.all(np.isfinite(T.reshape(len(T), -1)), axis=1)
    read = Rotation.from_matrix(T[ok, :3, :3]).as_quat()  # x, y, z, w of (qw, qx, qy, qz) read
    columns = np.column_stack([read[:, 3], read[:, 0], read[:, 1], read[:, 2]])  # c0..c3
    out[ok, :3, :3] = Rotation.from_quat(columns).as_matrix()  # c0..c3 as x, y, z, w
    return out


def _diagnose_order(
    exc: Exception,
    poses: dict[str, np.ndarray],
    fit: Callable[[Sequence[np.ndarray]], float],
) -> None:
    """Where a file read as qx,qy,qz,qw (the scalar last) fits well, refuse saying so."""
    import itertools
    import warnings

    from tandem.calibration.exceptions import CalibrationInputError, PoorFitWarning

    names = list(poses)
    for n in range(1, len(names) + 1):
        for swapped in itertools.combinations(names, n):
            trial = [_scalar_last(poses[k]) if k in swapped else poses[k] for k in names]
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", PoorFitWarning)
                    rms_m = fit(trial)
            except CalibrationInputError:
                continue
            files = " and ".join(f"{k}" for k in swapped)
            raise CalibrationInputError(
                f"{exc}\nRead with its quaternions as qx,qy,qz,qw (the scalar last), the {files} "
                f"file{'s' if n > 1 else ''} fit{'' if n > 1 else 's'} with an RMS residual of "
                f"{rms_m * 1e3:.3g} mm: write the quaternions in the header's order, qw,qx,qy,qz "
                "(the scalar first), and calibrate again"
            ) from None


def _outliers(visible: np.ndarray, r: Any) -> str:
    """The poses a RANSAC pivot fit left out, by their number among the file's poses."""
    rows = np.flatnonzero(visible)[~np.asarray(r.inliers)]
    return ", ".join(str(int(i) + 1) for i in rows) or "none"
