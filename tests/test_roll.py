"""A path's roll about the entry axis against wrist 3's range (tandem.control.roll)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from tandem.cli.main import main
from tandem.control.roll import AXIS_RADIUS_M, WristRoll, path_roll
from tandem.errors import InvalidInputError
from tandem.kinematics import default_cdm
from tandem.sim.experiment import build_trial, start_configuration
from tandem.sim.paths import save_path_csv
from tandem.sim.scene import default_scene


def loop(turns_deg: float, n: int, cable_m: float = 0.003, depth_m: float = 0.006) -> np.ndarray:
    """(n, 3) waypoints [m] in the cup frame: the CDM's tip bent by ``cable_m``, rolled round."""
    px, _, pz = default_cdm().position(cable_m)
    roll = np.radians(np.linspace(0.0, turns_deg, n))
    return np.column_stack([px * np.cos(roll), px * np.sin(roll), np.full(n, depth_m + pz)])


def test_path_roll_unwraps_the_short_way_and_skips_the_axis():
    P = loop(540.0, 28)
    roll = path_roll(P, None)
    assert roll[-1] == pytest.approx(math.radians(540.0))
    assert np.all(np.diff(roll) > 0)
    back = path_roll(P[::-1], None)  # the other way round: the same turns, negative
    assert back[-1] == pytest.approx(-math.radians(540.0))
    near = np.array([[AXIS_RADIUS_M / 2, 0.0, 0.03], [0.0, 0.004, 0.03], [-0.004, 0.0, 0.03]])
    assert path_roll(near, 0.0) == pytest.approx([math.pi / 2, math.pi])  # the first has none
    assert path_roll(near[:1], 0.0).size == 0


@pytest.mark.parametrize(("turns_deg", "turn"), [(380.0, -1), (540.0, -1), (-300.0, 0)])
def test_the_simulator_starts_wrist_3_on_the_branch_that_leaves_the_roll(turns_deg, turn):
    """1.5 turns ground against wrist 3's limit until the time limit; the start now unwinds.

    Wrist 3 starts at +23 degrees on these paths: a loop the positive way needs it a turn lower,
    one the other way fits as it is.
    """
    scene, cdm = default_scene(), default_cdm()
    kin = scene.kinematics(cdm)
    P = loop(turns_deg, 28)
    lower, upper = kin.arm.limits.lower[5], kin.arm.limits.upper[5]
    plain = start_configuration(scene, cdm, P[0])
    q0 = start_configuration(scene, cdm, P[0], P)
    assert q0[5] == pytest.approx(plain[5] + turn * 2 * math.pi)
    np.testing.assert_allclose(kin.state(q0).p_tip, kin.state(plain).p_tip, atol=1e-12)
    lo, hi = WristRoll.of(kin, scene.T_base_cup).needed(q0, P)
    assert lower <= lo and hi <= upper
    assert hi - lo == pytest.approx(math.radians(abs(turns_deg)), rel=0.02)
    build_trial(P, seed=0, scene=scene, cdm=cdm)  # not refused


def test_a_path_of_more_roll_than_wrist_3_has_is_refused_before_anything_moves(tmp_path):
    """2.1 turns, or 1.5 turns the way that no branch of wrist 3 leaves (it starts at +23°)."""
    scene, cdm = default_scene(), default_cdm()
    with pytest.raises(InvalidInputError, match=r"turns the tip 540° .* from -517° to 23°") as e:
        build_trial(loop(-540.0, 28), seed=0, scene=scene, cdm=cdm)
    assert "at most 697° one way and 383° the other; reverse the loop" in str(e.value)
    P = loop(760.0, 39)
    with pytest.raises(InvalidInputError) as caught:
        build_trial(P, seed=0, scene=scene, cdm=cdm, path_name="loop2")
    text = str(caught.value)
    for words in (
        "path loop2 turns the tip 760° about the entry axis (2.11 turns)",
        "beyond its limits [-360°, 360°]",
        "split the path",
        "nothing moved",
    ):
        assert words in text
    csv, out = tmp_path / "loop2.csv", tmp_path / "out"
    save_path_csv(csv, P)
    assert main(["experiment", "--path", str(csv), "--no-figures", "--out", str(out)]) == 2
    assert not out.exists()  # the --out made for it is not left behind, empty


def test_on_hardware_the_current_pose_is_the_start_and_the_message_says_to_unwind():
    scene, cdm = default_scene(), default_cdm()
    kin = scene.kinematics(cdm)
    P = loop(540.0, 28)
    q = start_configuration(scene, cdm, P[0])  # wrist 3 at +23°: 1.5 turns on would pass +360°
    wrist = WristRoll.of(kin, scene.T_base_cup)
    with pytest.raises(InvalidInputError, match="unwind wrist 3 by a turn before the run"):
        wrist.check(q, P, path="p", hardware=True)
    unwound = q.copy()
    unwound[5] -= 2 * math.pi
    wrist.check(unwound, P, path="p", hardware=True)


def test_an_igtl_port_in_use_leaves_no_run_directory(tmp_path, capsys):
    """The run directory was made first and left 'running', with a header-only ticks.csv."""
    import socket

    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "out"
    with socket.create_server(("127.0.0.1", 0)) as blocker:
        port = blocker.getsockname()[1]
        argv = ["run", "--config", str(root / "examples" / "sim.toml"), "--out", str(out)]
        assert (
            main([*argv, "--path", str(root / "examples" / "short-path.csv"), "--igtl", str(port)])
            == 2
        )
    assert "in use" in capsys.readouterr().err
    assert not out.exists()
