"""The mink peer of ``tandem bench``: its UR5 model, one tick, and the figures it returns."""

from __future__ import annotations

import math
import sys
from typing import Any

import numpy as np
import pytest

from tandem.bench import peer
from tandem.errors import InvalidInputError
from tandem.kinematics.arm import UR5

_OPTIONAL = "the mink peer is optional: pip install 'mink>=1.3,<2'"


@pytest.fixture(scope="module")
def mujoco() -> Any:
    pytest.importorskip("mink", reason=_OPTIONAL)
    return pytest.importorskip("mujoco", reason=_OPTIONAL)


@pytest.fixture(scope="module")
def mink_peer(mujoco: Any) -> peer.MinkPeer:
    return peer.MinkPeer()


def test_mjcf_site_matches_tandem_forward_kinematics(mujoco: Any) -> None:
    """MuJoCo puts the site where tandem's UR5 DH chain puts the flange plus 0.15 m along z."""
    model = mujoco.MjModel.from_xml_string(peer.ur5_mjcf())
    data = mujoco.MjData(model)
    arm = UR5()
    rng = np.random.default_rng(3)
    assert model.nq == 6 and model.njnt == 6
    for _ in range(8):
        q = rng.uniform(-math.pi, math.pi, size=6)
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        T_base_flange = arm.forward(q)
        p_expected = T_base_flange[:3, 3] + 0.15 * T_base_flange[:3, 2]
        site = data.site(peer.SITE_NAME)
        np.testing.assert_allclose(site.xpos, p_expected, rtol=0, atol=1e-9)
        np.testing.assert_allclose(site.xmat.reshape(3, 3), T_base_flange[:3, :3], atol=1e-9)


def test_mjcf_joints_span_two_turns(mujoco: Any) -> None:
    """Every hinge is limited to ±2π rad, the UR5's range, in joint order base to wrist."""
    model = mujoco.MjModel.from_xml_string(peer.ur5_mjcf())
    names = [model.joint(j).name for j in range(model.njnt)]
    assert names == list(peer.JOINT_NAMES)
    np.testing.assert_allclose(model.jnt_range, [[-2 * math.pi, 2 * math.pi]] * 6)
    assert np.all(model.body_mass[1:] > 0.0)


def test_tick_moves_the_site_by_the_step(mink_peer: peer.MinkPeer) -> None:
    """Integrating one tick's velocity moves the tool site by the commanded few-µm step."""
    q = peer.home_q() + 1e-4
    step = np.array([3.0, -1.0, 2.0]) * 1e-6
    v = mink_peer.tick(q, step)
    p0 = mink_peer.site_position()
    assert v.shape == (6,)
    assert np.all(np.abs(v) <= peer.SPEED_LIMIT_RAD_S + 1e-9)
    mink_peer.configuration.integrate_inplace(v, peer.DT_S)
    np.testing.assert_allclose(mink_peer.site_position() - p0, step, atol=1e-10)


def test_run_peer_returns_the_figures(mujoco: Any) -> None:
    """run_peer reports the peer as available with positive, finite tick figures."""
    out = peer.run_peer(ticks=50, seed=1)
    assert set(out) == {
        "name",
        "available",
        "ticks",
        "tick_median_us",
        "tick_p99_us",
        "solve_note",
    }
    assert out["available"] is True
    assert out["ticks"] == 50
    assert out["name"].startswith("mink ")
    for key in ("tick_median_us", "tick_p99_us"):
        assert math.isfinite(out[key]) and out[key] > 0.0
    assert out["tick_p99_us"] >= out["tick_median_us"]


def test_run_peer_rejects_no_ticks() -> None:
    """Asking for zero ticks is an input error, not an empty result."""
    with pytest.raises(InvalidInputError, match="ticks"):
        peer.run_peer(ticks=0)


def test_run_peer_without_mink_says_why(monkeypatch: pytest.MonkeyPatch) -> None:
    """Without mink the peer is reported unavailable, with the reason and the install command."""
    monkeypatch.setitem(sys.modules, "mink", None)  # `import mink` now raises ImportError
    out = peer.run_peer(ticks=5)
    assert out["available"] is False
    assert "mink" in out["reason"] and "pip install" in out["reason"]


def test_the_commit_recorded_is_tandems_not_the_current_folders(tmp_path, monkeypatch):
    """Run from another git repository, ``machine.commit`` is still this checkout's commit."""
    import shutil
    import subprocess
    from pathlib import Path

    from tandem.provenance import tandem_commit

    if shutil.which("git") is None:
        pytest.skip("git is not installed: no commit to record")
    other = tmp_path / "other"
    other.mkdir()
    env = {"GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t"}
    env["GIT_COMMITTER_EMAIL"] = "t@t"
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    subprocess.run(["git", "init", "-q"], cwd=other, check=True)
    subprocess.run(["git", "commit", "-q", "--allow-empty", "-m", "x"], cwd=other, check=True)
    monkeypatch.chdir(other)
    root = Path(__file__).resolve().parents[1]
    mine = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True
    )
    expected = mine.stdout.strip() if mine.returncode == 0 else ""  # "" outside a checkout
    theirs = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=other, capture_output=True, text=True
    ).stdout.strip()
    assert tandem_commit() == expected and tandem_commit() != theirs
