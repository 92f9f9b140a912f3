"""Run configurations: clear errors naming the key (exit 2, nothing moves), overrides, examples."""

from __future__ import annotations

import dataclasses
import io
import json
import re
import shutil
import socket
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from rich.console import Console

from tandem.cli.main import main
from tandem.config import ConfigError, RunConfig, load_config
from tandem.config.build import supervisor_settings
from tandem.config.loading import apply_overrides, parse_override
from tandem.errors import InvalidInputError
from tandem.kinematics import default_cdm
from tandem.session import Session
from tandem.sim.paths import paper_path, save_path_csv

ROOT = Path(__file__).resolve().parents[1]
SIM_TOML = ROOT / "examples" / "sim.toml"
LAB_TOML = ROOT / "examples" / "lab.toml"


@pytest.fixture(autouse=True)
def _wide_errors(monkeypatch):
    """Rich wraps at 80 columns when not on a terminal; keep each message on one line."""
    monkeypatch.setenv("COLUMNS", "1000")


@pytest.fixture(scope="module")
def short_path(tmp_path_factory) -> Path:
    f = tmp_path_factory.mktemp("paths") / "short.csv"
    save_path_csv(f, paper_path("paper2", default_cdm())[:8])
    return f


def tandem_run(capsys, tmp_path: Path, *args: str) -> tuple[int, str]:
    """``tandem run ARGS --json J --out O``: (exit status, stderr); checks nothing was written.

    With ``--check`` (which writes nothing: both would be refused) without ``--json``/``--out``.
    """
    summary, out = tmp_path / "summary.json", tmp_path / "out"
    outputs = [] if "--check" in args else ["--json", str(summary), "--out", str(out)]
    code = main(["run", *args, *outputs], console=Console(file=io.StringIO()))
    err = capsys.readouterr().err
    if code == 2:
        assert not summary.exists()  # a bad configuration runs nothing and reports nothing
        assert not out.exists() or not any(out.iterdir())
        assert "Traceback" not in err
    return code, err


def sim(short_path: Path, *sets: str) -> list[str]:
    argv = ["--config", str(SIM_TOML), "--set", f"run.path={json.dumps(str(short_path))}"]
    for s in sets:
        argv += ["--set", s]
    return argv


# -- errors that name the key ---------------------------------------------------------------------
def test_an_unknown_device_kind_names_the_key_and_the_kinds(capsys, tmp_path, short_path):
    """devices.arm.kind = "urx": exit 2, naming the key, the value and the kinds allowed."""
    code, err = tandem_run(capsys, tmp_path, *sim(short_path, 'devices.arm.kind="urx"'))
    assert code == 2
    assert "devices.arm.kind = 'urx'" in err and "'sim', 'ur_rtde'" in err


def test_a_table_without_its_kind_says_so(capsys, tmp_path):
    """A [devices.arm] table that forgets `kind` is told to set it, with the kinds allowed."""
    f = tmp_path / "nokind.toml"
    f.write_text('[devices.arm]\nhost = "192.168.1.10"\n')
    code, err = tandem_run(capsys, tmp_path, "--config", str(f))
    assert code == 2
    assert "devices.arm.kind is missing" in err and "'ur_rtde'" in err


def test_a_typo_in_a_key_suggests_the_key_meant(capsys, tmp_path):
    """[devices.arm] hots = ... is an unknown key: "did you mean 'host'", and host is missing."""
    f = tmp_path / "typo.toml"
    f.write_text('[devices.arm]\nkind = "ur_rtde"\nhots = "192.168.1.10"\n')
    code, err = tandem_run(capsys, tmp_path, "--config", str(f))
    assert code == 2
    assert "unknown key devices.arm.hots" in err and "did you mean 'host'?" in err
    assert "devices.arm.host: Field required" in err


def test_a_key_in_the_wrong_table_names_the_table_it_belongs_to():
    """[run] cable_max_mm is fixtures.cable_max_mm; a close name in the table wins the hint."""
    with pytest.raises(ConfigError, match=r"it is a key of another table: fixtures\.cable_max_mm"):
        load_config(None, ["run.cable_max_mm=4"])
    with pytest.raises(ConfigError, match=r"controller\.tracker_noise_mm or sim\.calibration\."):
        load_config(None, ["fixtures.tracker_noise_mm=0.3"])
    with pytest.raises(ConfigError, match=r"did you mean 'rate_hz'\?$"):
        load_config(None, ["run.rate_hx=100"])
    # A key of another kind of the same table: which kind has it (the hint named the key again).
    with pytest.raises(ConfigError, match=r"host is a key of devices\.arm with kind = 'ur_rtde'$"):
        load_config(None, ["devices.arm.kind='sim'", "devices.arm.host='1.2.3.4'"])


def test_a_confidence_given_as_a_percentage_says_so():
    with pytest.raises(ConfigError, match=r"99\.9: must be a fraction.*0\.999 for 99\.9 %"):
        load_config(None, ["calibration.confidence=99.9"])
    with pytest.raises(ConfigError, match=r"confidence = 1\.0: Input should be less than 1"):
        load_config(None, ["calibration.confidence=1.0"])
    # 1.5 and 50 as percentages are 0.015 and 0.5, no allowed confidence either: not suggested
    for value in ("1.5", "50"):
        with pytest.raises(ConfigError, match=r"Input should be less than 1$"):
            load_config(None, [f"calibration.confidence={value}"])


def test_a_value_out_of_range_names_the_key_the_value_and_the_bound(capsys, tmp_path, short_path):
    """controller.kp = -1: the key, the value and 'greater than 0'."""
    code, err = tandem_run(capsys, tmp_path, *sim(short_path, "controller.kp=-1"))
    assert code == 2
    assert "controller.kp = -1: Input should be greater than 0" in err


def test_mixing_simulated_and_real_devices_is_refused(capsys, tmp_path, short_path):
    """A real tracker with simulated arm and cable: the offending key is named."""
    code, err = tandem_run(capsys, tmp_path, *sim(short_path, 'devices.tracker.kind="ndi"'))
    assert code == 2
    assert "devices.tracker.kind = 'ndi'" in err and "make every device 'sim' or none" in err


def test_a_missing_calibration_file_is_named_with_its_key_from_the_config_folder(
    capsys, tmp_path, short_path
):
    """calibration.handeye = "calib/none.json" is looked for next to the config, and named."""
    folder = tmp_path / "configs"
    folder.mkdir()
    f = folder / "files.toml"
    f.write_text(
        f"[run]\npath = {json.dumps(str(short_path))}\n"
        '[calibration]\nsource = "files"\nhandeye = "calib/none.json"\n'
        'pivot = "calib/pivot.json"\nentry_axis_ref = [0.0, 0.0, 1.0]\n'
    )
    code, err = tandem_run(capsys, tmp_path, "--config", str(f))
    assert code == 2
    expected = folder.resolve() / "calib" / "none.json"
    assert f"calibration.handeye = '{expected}': cannot read it: No such file" in err


def test_limits_that_exclude_the_path_refuse_it_before_motion_naming_waypoints(
    capsys, tmp_path, short_path
):
    """A 1 mm cable range cannot bend to waypoints 6-8: refused, naming them (exit 2)."""
    code, err = tandem_run(capsys, tmp_path, *sim(short_path, "fixtures.cable_max_mm=1"))
    assert code == 2
    assert "3 of 8 waypoints lie outside the reachable workspace" in err
    assert "#6 " in err and "#8 " in err and "cable 0-1 mm" in err


def test_a_start_pose_outside_a_hard_fixture_is_refused_and_nothing_moves(tmp_path, short_path):
    """The arm 6 mm off the RCM: run() refuses naming the fixture and its key; nothing moved."""
    session = Session.open(load_config(SIM_TOML, [f"run.path={json.dumps(str(short_path))}"]))
    try:
        world = session.trial.world
        world.arm.q = world.arm.q + np.array([0.02, 0, 0, 0, 0, 0])
        q0 = world.true_q()
        out = tmp_path / "out"
        with pytest.raises(InvalidInputError) as info:
            session.run(out_dir=out, json_file=tmp_path / "summary.json")
        text = str(info.value)
        assert "outside the hard fixture 'rcm'" in text and "fixtures.rcm_radius_mm" in text
        assert "nothing moved" in text
        assert world.time_s == 0.0 and np.array_equal(world.true_q(), q0)
        assert not out.exists() and not (tmp_path / "summary.json").exists()
    finally:
        session.close()


@pytest.mark.parametrize(
    ("key", "host", "said"),
    [
        ("devices.arm.host", "192.168.1.300", "is not an IPv4 address (four numbers 0-255,"),
        ("devices.arm.host", "192.168.1.10:30004", "without a port (the port is the adapter's"),
        ("devices.arm.host", "http://192.168.1.10", "or a scheme (http://)"),
        ("devices.arm.host", "ur5 lab", "or a host name, without a port"),
        ("igtl.host", "0.0.0.0:18944", "without a port"),
        ("devices.arm.host", "[::1]", "an IPv6 address without its brackets"),
        ("devices.arm.host", "192.168.001.010", "without leading zeros"),
    ],
)
def test_a_malformed_host_is_refused_at_load_naming_its_key(key, host, said):
    """192.168.1.300 or a host with its port reached the connect: "Name or service not known"."""
    with pytest.raises(ConfigError, match=re.escape(f"{key} = {host!r}: ")) as info:
        load_config(LAB_TOML, [f"{key}={json.dumps(host)}"])
    assert said in str(info.value)


def test_an_openigtlink_rate_above_the_tick_rate_is_refused():
    """igtl.rate_hz = 1e6 was accepted: the stream sends one pose a tick at most (125 Hz)."""
    with pytest.raises(ConfigError, match=r"igtl\.rate_hz = 1e\+06 is above run\.rate_hz = 125"):
        load_config(SIM_TOML, ["igtl.port=18946", "igtl.rate_hz=1000000"])
    assert load_config(SIM_TOML, ["igtl.port=18946", "igtl.rate_hz=125"]).igtl.rate_hz == 125


def test_a_host_name_or_an_ipv6_address_is_a_host():
    for host in ("ur5.local", "ur-5", "::1", "fe80::1", "10.0.0.2", "ur5_lab", "robot.local."):
        assert load_config(LAB_TOML, [f"devices.arm.host={json.dumps(host)}"]).devices.arm.host


def test_an_unreachable_ur_host_fails_at_the_arm_with_its_key(capsys, tmp_path):
    """lab.toml with its files present and host 127.0.0.1: the arm fails first, exit 2."""
    pytest.importorskip("rtde_control", reason="ur_rtde is not installed (tandem[hardware])")
    with socket.socket() as s:
        s.settimeout(0.5)
        if s.connect_ex(("127.0.0.1", 30004)) == 0:
            pytest.skip("something listens on 127.0.0.1:30004 (the RTDE port): not unreachable")
    cfg_dir = tmp_path / "lab"
    calib = cfg_dir / "calib"
    data = tmp_path / "data"
    quiet = Console(file=io.StringIO())
    assert main(["calibrate", "simulate", "--out", str(data)], console=quiet) == 0
    calib.mkdir(parents=True)
    argv_he = ["calibrate", "handeye", "--robot", str(data / "flange_poses.csv")]
    argv_he += ["--tracker", str(data / "jig_poses.csv"), "--json", str(calib / "handeye.json")]
    assert main(argv_he, console=quiet) == 0
    argv_pv = ["calibrate", "pivot", "--poses", str(data / "pivot_poses.csv")]
    assert main([*argv_pv, "--json", str(calib / "pivot.json")], console=quiet) == 0
    argv_cdm = ["calibrate", "cdm", "--samples", str(data / "cdm_samples.csv")]
    assert main([*argv_cdm, "--out", str(calib / "cdm.json")], console=quiet) == 0
    (cfg_dir / "roms").mkdir()
    for rom in ("reference.rom", "cdm_tip.rom"):
        (cfg_dir / "roms" / rom).write_bytes(b"")  # never read: the arm is connected first
    text = LAB_TOML.read_text()
    assert 'host = "192.168.1.10"' in text
    (cfg_dir / "lab.toml").write_text(text.replace('host = "192.168.1.10"', 'host = "127.0.0.1"'))
    code, err = tandem_run(capsys, tmp_path, "--config", str(cfg_dir / "lab.toml"))
    assert code == 2
    message = err[err.index("error:") :]
    assert message.startswith("error: devices.arm: ur: disconnected:")
    assert "127.0.0.1" in message
    assert "devices.cable" not in message and "devices.tracker" not in message
    assert "watchdog" not in err
    # The watchdog switched off is said before the arm connects (it was silent: a review).
    from tandem.session import WatchdogOffWarning

    argv = ["--config", str(cfg_dir / "lab.toml"), "--set", "devices.arm.watchdog_hz=0"]
    with warnings.catch_warnings():
        warnings.simplefilter("always", WatchdogOffWarning)  # (the suite makes warnings errors)
        code, err = tandem_run(capsys, tmp_path, *argv)
    assert code == 2
    said = err.index("warning: devices.arm.watchdog_hz = 0 switches the UR's watchdog off")
    assert said < err.index("error: devices.arm: ur: disconnected:")


def test_a_malformed_toml_file_is_a_clear_error(capsys, tmp_path):
    """An unclosed table header: 'is not valid TOML' with the line."""
    f = tmp_path / "bad.toml"
    f.write_text("[run\npath = 'paper1'\n")
    code, err = tandem_run(capsys, tmp_path, "--config", str(f))
    assert code == 2
    assert f"config {f} is not valid TOML" in err and "line 1" in err


def test_a_directory_given_as_config_is_a_clear_error(capsys, tmp_path):
    """--config DIR: 'it is a directory'."""
    folder = tmp_path / "a_folder"
    folder.mkdir()
    code, err = tandem_run(capsys, tmp_path, "--config", str(folder))
    assert code == 2
    assert f"cannot read config {folder}: it is a directory" in err


# -- --set ----------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("item", "keys", "value"),
    [
        ("controller.kp=0.6", ["controller", "kp"], 0.6),
        ("igtl.port=18944", ["igtl", "port"], 18944),
        ('controller.mode="paper"', ["controller", "mode"], "paper"),
        ("controller.mode=paper", ["controller", "mode"], "paper"),  # not TOML: a string
        ("run.path=/tmp/a path.csv", ["run", "path"], "/tmp/a path.csv"),
        ("calibration.entry_axis_ref=[0, 0, 1]", ["calibration", "entry_axis_ref"], [0, 0, 1]),
        ("igtl.rate_hz = 30", ["igtl", "rate_hz"], 30),
        ("sim.truth.backlash_mm=0.2", ["sim", "truth", "backlash_mm"], 0.2),
        ("a.b=x=y", ["a", "b"], "x=y"),
    ],
)
def test_set_reads_values_as_toml_else_as_strings(item, keys, value):
    """Numbers, quoted strings, arrays and dotted keys as TOML; anything else as the text."""
    assert parse_override(item) == (keys, value)


@pytest.mark.parametrize(
    ("item", "message"),
    [
        ("controller.kp", "--set takes KEY=VALUE"),
        ("controller..kp=1", "is not a dotted key"),
        ("=1", "is not a dotted key"),
    ],
)
def test_set_refuses_malformed_items(item, message):
    """An item without '=' or with an empty key part is a ConfigError saying what is expected."""
    with pytest.raises(ConfigError, match=message):
        parse_override(item)


def test_set_writes_nested_keys_into_new_tables_and_refuses_a_value_as_a_table():
    """a.b.c=1 creates the tables; controller.kp.x=1 when kp is a value is an error."""
    raw = {"controller": {"kp": 0.8}}
    out = apply_overrides(raw, ["sim.truth.backlash_mm=0.2", "controller.kd=0.1"])
    assert out == {"controller": {"kp": 0.8, "kd": 0.1}, "sim": {"truth": {"backlash_mm": 0.2}}}
    assert raw == {"controller": {"kp": 0.8}}  # the input is not changed
    with pytest.raises(ConfigError, match="kp is a value, not a table"):
        apply_overrides(raw, ["controller.kp.x=1"])


def test_set_overrides_the_file_and_is_validated(capsys, tmp_path, short_path):
    """--set reaches nested keys of the file; a bad value through --set names the key too."""
    cfg = load_config(SIM_TOML, ["sim.truth.backlash_mm=0.2", "controller.mode=paper"])
    assert cfg.sim.truth.backlash_mm == 0.2 and cfg.controller.mode == "paper"
    assert load_config(SIM_TOML).sim.truth.backlash_mm == 0.4  # the file's own value
    code, err = tandem_run(capsys, tmp_path, *sim(short_path, "controller.mode=fast"))
    assert code == 2
    assert "controller.mode = 'fast'" in err and "'paper' or 'tandem'" in err
    code, err = tandem_run(capsys, tmp_path, *sim(short_path, "controller.kp.x=1"))
    assert code == 2 and "kp is a value, not a table" in err


# -- file names ---------------------------------------------------------------------------------
def test_relative_file_names_are_taken_from_the_config_folder(
    capsys, tmp_path, short_path, monkeypatch
):
    """run.path = "short.csv" next to the config runs from anywhere; --set paths stay as given."""
    folder = tmp_path / "cfg"
    folder.mkdir()
    shutil.copy(short_path, folder / "short.csv")
    f = folder / "run.toml"
    f.write_text('[run]\npath = "short.csv"\n')
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    assert load_config(f).run.path == str(folder.resolve() / "short.csv")
    assert load_config(f, ['run.path="other.csv"']).run.path == "other.csv"  # from the cwd
    code, _ = tandem_run(capsys, tmp_path, "--config", str(f))
    assert code == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["path"] == "short" and summary["status"] == "completed"


# -- the examples -------------------------------------------------------------------------------
def test_the_example_configs_validate():
    """sim.toml is all-simulated; lab.toml names the paper's UR5, EPOS and Polaris, from files."""
    sim_cfg = load_config(SIM_TOML)
    assert isinstance(sim_cfg, RunConfig) and sim_cfg.devices.simulated
    lab = load_config(LAB_TOML)
    assert lab.devices.kinds() == {"arm": "ur_rtde", "cable": "epos", "tracker": "ndi"}
    assert lab.calibration.source == "files"
    assert lab.calibration.handeye == str(LAB_TOML.parent / "calib" / "handeye.json")
    assert lab.devices.tracker.romfiles[0] == str(LAB_TOML.parent / "roms" / "reference.rom")


@pytest.mark.parametrize("check", [True, False], ids=["check", "run"])
def test_lab_toml_fails_only_on_its_missing_calibration_files(capsys, tmp_path, check):
    """Without calib/ next to it, lab.toml stops at the first file, naming its key (exit 2)."""
    args = ["--config", str(LAB_TOML)] + (["--check"] if check else [])
    code, err = tandem_run(capsys, tmp_path, *args)
    assert code == 2
    cdm = LAB_TOML.parent / "calib" / "cdm.json"
    assert f"error: calibration.cdm = '{cdm}': cannot read it: No such file or directory" in err


def test_check_on_sim_toml_prints_the_table_and_moves_nothing(capsys):
    """--check: exit 0, every device, fixture and the path ok; the simulated robot stays put."""
    buf = io.StringIO()
    code = main(["run", "--config", str(SIM_TOML), "--check"], console=Console(file=buf, width=200))
    out = buf.getvalue()
    assert code == 0, capsys.readouterr().err
    assert "tandem run --check (nothing moved)" in out
    for row in ("devices.arm (sim)", "devices.cable (sim)", "devices.tracker (sim)"):
        assert row in out
    for row in ("fixture rcm", "fixture axis_cone", "fixture wall", "tracked tip", "path paper2"):
        assert row in out
    for row in ("true rcm (simulator)", "true axis_cone (simulator)", "true wall (simulator)"):
        assert row in out
    assert "OUTSIDE" not in out and "FAILED" not in out and "DISAGREES" not in out
    session = Session.open(load_config(SIM_TOML))
    try:
        world = session.trial.world
        q0 = world.true_q()
        rows, ok = session.check()
        assert ok
        tracker_row = ("devices.tracker (sim)", "ok", "frame 3, tip visible, RMS fit error 0.35 mm")
        assert tracker_row in rows
        held = ("fixtures held", "ok", "as configured (the calibration carries no uncertainty, ")
        assert any(r[:2] == held[:2] and r[2].startswith(held[2]) for r in rows)  # (the truth)
        assert np.array_equal(world.true_q(), q0)
        assert np.array_equal(world.arm.qd, np.zeros(6))
        # A marker the supervisor would not believe fails the check, naming the limit.
        sup = session.runner.supervisor
        sup.settings = dataclasses.replace(sup.settings, tracker_max_fit_error_m=0.0002)
        rows, ok = session.check()
        assert not ok
        (row,) = [r for r in rows if r[0] == "devices.tracker (sim)"]
        assert row[1] == "POOR FIT" and "tracker_max_fit_error_mm = 0.2 mm" in row[2]
    finally:
        session.close()


def _calibration_files(tmp_path: Path) -> tuple[Path, Path, Path, list[str]]:
    """``calibrate simulate`` data, its hand-eye and pivot results, and the --set items for them.

    Returns the data folder, the hand-eye and pivot JSON files and the items of
    ``calibration.source = 'files'`` (without an entry axis).
    """
    quiet = Console(file=io.StringIO())
    data = tmp_path / "sim"
    assert main(["calibrate", "simulate", "--out", str(data)], console=quiet) == 0
    he, pv = tmp_path / "he.json", tmp_path / "pv.json"
    argv = ["calibrate", "handeye", "--robot", str(data / "flange_poses.csv")]
    assert main([*argv, "--tracker", str(data / "jig_poses.csv"), "--json", str(he)]) == 0
    argv = ["calibrate", "pivot", "--poses", str(data / "pivot_poses.csv"), "--json", str(pv)]
    assert main(argv, console=quiet) == 0
    files = [
        "calibration.source='files'",
        f"calibration.handeye={json.dumps(str(he))}",
        f"calibration.pivot={json.dumps(str(pv))}",
    ]
    return data, he, pv, files


def test_check_in_the_simulator_shows_the_true_fixtures_of_a_wrong_entry_axis(tmp_path):
    """A wrong entry axis passes every believed row; the simulator's true rows show it.

    Files from calibrate simulate with lab.toml's axis [0, 0, 1]: --check passed, and the run
    then violated the true cone and wall from its first tick. --check now shows the true margins
    (simulation only); with truth.json's entry_axis_ref and cup_x_axis_ref it passes.
    """
    data, he, pv, files = _calibration_files(tmp_path)
    truth_file = json.loads((data / "truth.json").read_text())
    true_axis, true_x = truth_file["entry_axis_ref"], truth_file["cup_x_axis_ref"]
    for axis, expect_ok in (([0.0, 0.0, 1.0], False), (true_axis, True)):
        items = [f"calibration.entry_axis_ref={json.dumps(axis)}"]
        items.append(f"calibration.cup_x_axis_ref={json.dumps(true_x)}")
        cfg = load_config(SIM_TOML, [*files, *items])
        session = Session.open(cfg)
        try:
            rows, ok = session.check()
        finally:
            session.close()
        truth = {name: result for name, result, _ in rows if name.endswith("(simulator)")}
        believed = {name: result for name, result, _ in rows if name.startswith("fixture ")}
        assert set(believed.values()) == {"ok"}  # what the system believes looks fine either way
        assert ok is expect_ok
        if expect_ok:
            assert set(truth.values()) == {"ok"}
        else:
            assert truth["true axis_cone (simulator)"] == "OUTSIDE"


def test_check_in_the_simulator_shows_a_path_turned_about_the_entry_axis(tmp_path):
    """A cup frame turned about the entry axis shows in --check's true path row.

    The true entry axis without truth.json's cup_x_axis_ref: every fixture row passed, and the
    run followed a path turned 40 degrees about the axis (true mean error 7 mm). With the cup's
    x direction it passes.
    """
    data, _, _, files = _calibration_files(tmp_path)
    truth_file = json.loads((data / "truth.json").read_text())
    items = [*files, f"calibration.entry_axis_ref={json.dumps(truth_file['entry_axis_ref'])}"]
    with_x = f"calibration.cup_x_axis_ref={json.dumps(truth_file['cup_x_axis_ref'])}"
    for extra, expect_ok in (([], False), ([with_x], True)):
        session = Session.open(load_config(SIM_TOML, [*items, *extra]))
        try:
            rows, ok = session.check()
        finally:
            session.close()
        path = next(r for r in rows if r[0] == "true path (simulator)")
        assert ok is expect_ok
        assert path[1] == ("ok" if expect_ok else "MISPLACED")
        offset_mm = float(path[2].split()[2])
        assert (offset_mm < 1.0) if expect_ok else (offset_mm > 3.0)


def test_check_flags_a_tracked_tip_far_from_the_model_tip():
    """A hand-eye calibration 10 mm off (F_TR): --check's tracked tip disagrees, and fails."""
    import dataclasses

    from tandem.kinematics.transforms import make_transform

    session = Session.open(load_config(SIM_TOML))
    try:
        rows, ok = session.check()
        tip = next(r for r in rows if r[0] == "tracked tip")
        assert ok and tip[1] == "ok"
        shift = make_transform(np.eye(3), [0.0, 0.010, 0.0])
        off = session.calibration.T_base_ref @ shift
        session.calibration = dataclasses.replace(session.calibration, T_base_ref=off)
        rows, ok = session.check()
        tip = next(r for r in rows if r[0] == "tracked tip")
        assert not ok and tip[1] == "DISAGREES"
        assert 8.0 < float(tip[2].split()[0]) < 12.0  # 10 mm, less the model's own error
        assert "check the hand-eye calibration" in tip[2]
    finally:
        session.close()


@pytest.mark.parametrize(
    ("override", "words"),
    [
        ('devices.tracker.reference_tool="ref"', "devices.tracker: reference_tool must be one of"),
        ('devices.tracker.tool_names=["reference"]', "devices.tracker.tool_names = ['reference']"),
        ("run.rate_hz=250", "run.rate_hz = 250 is above the CB3 controller's 125 Hz"),
        ('devices.tracker.romfiles=["nowhere/a.rom", "nowhere/b.rom"]', "romfiles[0]"),
        (  # 1000 rpm through 24:1 at 1 mm a turn: 0.694 mm/s of the 1 mm/s the controller plans
            "devices.cable.profile_velocity_rpm=1000",
            "moves the cable at 0.694 mm/s (through gear_ratio = 24 at cable_mm_per_rev = 1), "
            "slower than fixtures.cable_speed_mm_s = 1 that the controller plans with: the drive "
            "would lag every cable step; raise the profile velocity to at least 1440 rpm",
        ),
    ],
)
def test_every_device_setting_is_checked_before_any_device_connects(monkeypatch, override, words):
    """A wrong device or rate setting is named before the arm is even tried (no connection)."""
    from tandem import session as session_module
    from tandem.hardware import ur

    tried: list[str] = []

    def arm_connects(settings):
        tried.append(settings.host)
        raise AssertionError("the arm was connected before the settings were checked")

    monkeypatch.setattr(ur, "URArm", arm_connects)
    cfg = load_config(LAB_TOML, [override])
    with pytest.raises(InvalidInputError) as info:
        session_module.open_devices(cfg)
    assert words in str(info.value)
    assert tried == []


def test_a_simulated_tracker_slower_than_the_age_limit_is_refused():
    """Frames up to latency + one period old, at or above the age limit, are refused.

    The run could not start: the configuration names the three keys.
    """
    with pytest.raises(ConfigError, match=r"sim\.tracker\.latency_ms = 1000 .* 1\.02 s old"):
        load_config(SIM_TOML, ["sim.tracker.latency_ms=1000"])
    with pytest.raises(ConfigError, match=r"rate_hz = 4 .* 0\.265 s old"):
        load_config(SIM_TOML, ["sim.tracker.rate_hz=4"])
    cfg = load_config(SIM_TOML, ["sim.tracker.latency_ms=150", "supervisor.tracker_max_age_s=0.5"])
    assert cfg.sim.tracker.latency_ms == 150


def test_a_tracker_too_noisy_for_the_jump_check_is_refused():
    """A frame's noise must not trip supervisor.tip_jump_mm: at least 4 times the RMS noise."""
    with pytest.raises(
        ConfigError, match=r"sim\.tracker\.noise_rms_mm = 1\.5 mm would trip .*6 mm"
    ):
        load_config(SIM_TOML, ["sim.tracker.noise_rms_mm=1.5"])
    with pytest.raises(ConfigError, match=r"controller\.tracker_noise_mm = 2 mm would trip"):
        load_config(LAB_TOML, ["controller.tracker_noise_mm=2"])
    fits = "supervisor.tracker_max_fit_error_mm=2"  # (the simulated fit error is the noise)
    cfg = load_config(SIM_TOML, ["sim.tracker.noise_rms_mm=1.5", "supervisor.tip_jump_mm=8", fits])
    assert cfg.supervisor.tip_jump_mm == 8
    with pytest.raises(ConfigError, match=r"tracker_jump_mm = 3 mm has no effect without"):
        load_config(SIM_TOML, ["faults.tracker_jump_mm=3"])


def test_a_simulated_tracker_noisier_than_the_fit_error_limit_is_refused():
    """The simulated tracker reports its noise as the fit error: above the limit, no frame counts."""
    over = ["sim.tracker.noise_rms_mm=1.2", "supervisor.tip_jump_mm=6"]
    with pytest.raises(
        ConfigError, match=r"noise_rms_mm = 1\.2 mm.*supervisor\.tracker_max_fit_error_mm = 1 mm"
    ):
        load_config(SIM_TOML, over)
    raised = load_config(SIM_TOML, [*over, "supervisor.tracker_max_fit_error_mm=1.5"])
    settings = supervisor_settings(raised)
    assert settings.tracker_max_fit_error_m == pytest.approx(0.0015)
    assert load_config(LAB_TOML, []).supervisor.tracker_max_fit_error_mm == 1.0  # real: no noise


def test_the_reading_speed_factor_a_stop_names_is_a_key():
    """An encoder glitch's stop named supervisor.reading_speed_factor, which was no key."""
    assert supervisor_settings(load_config(SIM_TOML, [])).reading_speed_factor == 1.5
    cfg = load_config(SIM_TOML, ["supervisor.reading_speed_factor=2"])
    assert supervisor_settings(cfg).reading_speed_factor == 2.0
    with pytest.raises(ConfigError, match=r"supervisor\.reading_speed_factor"):
        load_config(SIM_TOML, ["supervisor.reading_speed_factor=0.5"])


@pytest.mark.parametrize(
    ("overrides", "named"),
    [
        (["faults.arm_error_at_s=5"], ["faults.arm_error_at_s = 5.0"]),
        (
            ["sim.tracker.noise_rms_mm=0.1", "sim.truth.backlash_mm=1"],
            ["sim.tracker.noise_rms_mm = 0.1", "sim.truth.backlash_mm = 1.0"],
        ),
        (["run.seed=5"], ["run.seed = 5", "seeds the simulated devices' noise"]),  # (was silent)
    ],
)
def test_simulator_settings_with_real_devices_are_refused_naming_them(overrides, named):
    """[faults] and [sim] in a lab configuration would be ignored: refused, each key named."""
    assert load_config(LAB_TOML).devices.kinds()["arm"] == "ur_rtde"  # valid without them
    with pytest.raises(ConfigError, match="would have no effect") as info:
        load_config(LAB_TOML, overrides)
    for key in named:
        assert key in str(info.value)
    assert load_config(SIM_TOML, overrides).faults is not None  # the simulator takes them


@pytest.mark.parametrize("cable_max_mm", ["18", "4.5"])
def test_a_cable_range_up_to_the_models_own_end_is_accepted(short_path, cable_max_mm):
    """18 mm is the stand-in model's 0.018 m: the cable limit in mm converts to it exactly.

    (18 * 1e-3 is 0.018000000000000002, which the position limits once refused after the
    configuration check had passed it.)
    """
    path = f"run.path={json.dumps(str(short_path))}"
    cfg = load_config(SIM_TOML, [path, f"fixtures.cable_max_mm={cable_max_mm}"])
    session = Session.open(cfg)
    limits = next(f for f in session.runner.controller.fixtures if f.name == "position_limits")
    assert limits.upper[6] == float(cable_max_mm) / 1000.0
    session.close()


@pytest.mark.parametrize(
    ("value", "words"),
    [
        ("[]", "teleop.sample_fractions = []: List should have at least 1 item"),
        ("[0.5, 1.5]", "teleop.sample_fractions[1] = 1.5: Input should be less than or equal to 1"),
        ("[0]", "teleop.sample_fractions[0] = 0: Input should be greater than 0"),
    ],
)
def test_lesion_sample_fractions_are_checked_naming_the_item(value, words):
    """An empty list (once a traceback in the teleop session) or a fraction outside (0, 1]."""
    with pytest.raises(ConfigError) as info:
        load_config(SIM_TOML, [f"teleop.sample_fractions={value}"])
    assert words in str(info.value)


def test_experiment_takes_its_seed_from_the_configuration_unless_given(tmp_path, short_path):
    """run.seed = 3 in --config: the trial runs seed 3 (it once ran 0); --seed 4 wins."""
    cfg = tmp_path / "my.toml"
    cfg.write_text(f"[run]\nseed = 3\npath = {json.dumps(str(short_path))}\n")
    for extra, seed in (([], 3), (["--seed", "4"], 4)):
        js = tmp_path / f"r{seed}.json"
        argv = ["experiment", "--config", str(cfg), "--json", str(js), *extra]
        assert main(argv, console=Console(file=io.StringIO())) == 0
        assert [t["seed"] for t in json.loads(js.read_text())["trials"]] == [seed]


@pytest.mark.parametrize(
    ("item", "words"),
    [
        ("controller.tip_speed_mm_s=0.0005", "at least 0.01 mm/s; .* a speed in m/s given as"),
        ("fixtures.rcm_radius_mm=0.002", "at least 0.1 mm; .* a radius in metres given as mm"),
        ("fixtures.cable_speed_mm_s=0.001", "at least 0.01 mm/s; .* a speed in m/s given as"),
        ("teleop.max_speed_mm_s=0.002", "at least 0.01 mm/s; .* a speed in m/s given as"),
        ("controller.kp=nan", "controller.kp = nan: Input should be a finite number"),
    ],
)
def test_speeds_and_radii_written_in_metres_are_refused(item, words):
    """0.0005 "mm/s" (0.5 mm/s as m/s) ran for hours; a 0.002 "mm" RCM stopped infeasible.

    The refusal says which unit mistake it probably is; a nan is refused as not finite.
    """
    with pytest.raises(ConfigError, match=words):
        load_config(SIM_TOML, [item])


def test_check_fails_when_the_tip_marker_is_out_of_sight():
    """The tip marker hidden from the start: the tracked-tip row is not checked, and --check fails."""
    cfg = load_config(SIM_TOML, ["faults.tracker_dropout_at_s=0", "faults.tracker_dropout_s=1.0"])
    session = Session.open(cfg)
    try:
        rows, ok = session.check()
    finally:
        session.close()
    assert not ok
    assert ("tracked tip", "NOT CHECKED", "the tip marker is not visible") in rows


def test_calibration_files_tighten_the_fixtures_as_the_simulated_calibration_does(tmp_path):
    """Calibration files carry their covariance, and a run on them tightens by it.

    (The files once carried none, and a lab run used the configured fixtures untightened.) The
    same data calibrated in the simulator tighten the RCM and the cone alike; files without a
    covariance are used with a warning that says the fixtures are not tightened (in the
    simulator; on real devices they are refused).
    """
    from tandem.calibration.system import SystemCalibration
    from tandem.config.build import UntightenedWarning, calibration_from_files, load_cdm
    from tandem.sim.scene import default_scene

    data, he, pv, files = _calibration_files(tmp_path)
    scene = default_scene()  # the entry axis as planning gives it, in the reference frame
    scene_axis = (np.linalg.inv(scene.T_base_ref) @ scene.T_base_cup)[:3, 2]
    files = [
        *files,
        f"calibration.entry_axis_ref={json.dumps(scene_axis.tolist())}",
    ]
    cfg = load_config(SIM_TOML, files)
    cal: SystemCalibration = calibration_from_files(cfg, load_cdm(cfg))
    m = cal.margins(0.999)
    sim_cfg = load_config(SIM_TOML, ["calibration.source='simulated'"])
    simulated = Session.open(sim_cfg)
    try:
        ref = simulated.calibration.margins(0.999)
    finally:
        simulated.close()
    assert m is not None and ref is not None
    assert m.rcm_m == pytest.approx(ref.rcm_m, rel=0.05) and m.rcm_m > 5e-4
    assert m.cone_rad == pytest.approx(ref.cone_rad, rel=0.05)
    # The CDM fit's file carries its straight-length uncertainty: the wall is tightened alike.
    cdm_file = tmp_path / "cdm.json"
    argv = ["calibrate", "cdm", "--samples", str(data / "cdm_samples.csv"), "--out", str(cdm_file)]
    assert main(argv, console=Console(file=io.StringIO())) == 0
    with_cdm = load_config(SIM_TOML, [*files, f"calibration.cdm={json.dumps(str(cdm_file))}"])
    wall = calibration_from_files(with_cdm, load_cdm(with_cdm)).margins(0.999)
    assert wall is not None and wall.wall_m == pytest.approx(ref.wall_m, rel=1e-3)
    assert wall.wall_m > m.wall_m  # the stand-in CDM records no fit: the wall without it
    recorded = json.loads(cdm_file.read_text())
    del recorded["straight_length_sd_m"]  # a file of an older tandem calibrate cdm
    cdm_file.write_text(json.dumps(recorded))
    with pytest.warns(UntightenedWarning, match="the wall is tightened without the CDM fit"):
        calibration_from_files(with_cdm, load_cdm(with_cdm))
    on_devices = _on_real_devices(with_cdm)
    with pytest.raises(InvalidInputError, match=r"on real devices the wall must be tightened"):
        calibration_from_files(on_devices, load_cdm(on_devices))
    old = json.loads(he.read_text())
    del old["covariance_rad_m"]
    he.write_text(json.dumps(old))
    with pytest.warns(UntightenedWarning, match="handeye carries no .*the fixtures are NOT tight"):
        assert calibration_from_files(cfg, load_cdm(cfg)).uncertainty is None
    # On real devices such a file is refused: one stderr line was the only sign (a review).
    on_devices = _on_real_devices(cfg)
    with pytest.raises(InvalidInputError, match=r"handeye carries no covariance .* on real dev"):
        calibration_from_files(on_devices, load_cdm(on_devices))


def _on_real_devices(cfg):
    """``cfg`` with lab.toml's real devices in place of the simulated ones (nothing connects)."""
    lab = load_config(LAB_TOML)
    assert not lab.devices.simulated
    return cfg.model_copy(update={"devices": lab.devices})


@pytest.mark.parametrize(
    ("which", "field", "n"),
    [("he", "covariance_rad_m", 12), ("pv", "pivot_covariance_mm2", 3)],
)
def test_a_covariance_with_a_negative_variance_is_refused(tmp_path, which, field, n):
    """-I was accepted: the margins clip variances at 0, so the fixtures were not tightened."""
    from tandem.config.build import calibration_from_files, load_cdm

    _, he, pv, files = _calibration_files(tmp_path)
    f = {"he": he, "pv": pv}[which]
    data = json.loads(f.read_text())
    good = np.array(data[field])
    data[field] = (-np.eye(n)).tolist()
    f.write_text(json.dumps(data))
    cfg = load_config(SIM_TOML, [*files, "calibration.entry_axis_ref=[0.0, 0.0, 1.0]"])
    with pytest.raises(InvalidInputError, match=f"{field} must be positive semi-definite.*-1"):
        calibration_from_files(cfg, load_cdm(cfg))
    data[field] = (good + 0.0).tolist()  # the file's own covariance (rounded) still loads
    f.write_text(json.dumps(data))
    assert calibration_from_files(cfg, load_cdm(cfg)).uncertainty is not None


@pytest.mark.parametrize(
    ("which", "field", "n"),
    [("he", "covariance_rad_m", 12), ("pv", "pivot_covariance_mm2", 3)],
)
def test_a_covariance_that_claims_an_exact_calibration_is_refused(tmp_path, which, field, n):
    """All zeros: refused, naming the field.

    It was accepted without a word, and the fixtures were used untightened (the RCM's 2 mm against
    0.97 mm from the file's own covariance), while a file with no covariance is warned about.
    """
    from tandem.config.build import calibration_from_files, load_cdm

    _, he, pv, files = _calibration_files(tmp_path)
    f = {"he": he, "pv": pv}[which]
    data = json.loads(f.read_text())
    data[field] = np.zeros((n, n)).tolist()
    f.write_text(json.dumps(data))
    cfg = load_config(SIM_TOML, [*files, "calibration.entry_axis_ref=[0.0, 0.0, 1.0]"])
    with pytest.raises(InvalidInputError, match=rf"{field} must give every parameter a variance"):
        calibration_from_files(cfg, load_cdm(cfg))


def test_a_cdm_fit_that_claims_an_exact_straight_length_is_refused(tmp_path):
    """straight_length_sd_m = 0 in a fitted CDM file left the wall untightened without a word."""
    from tandem.config.build import calibration_from_files, load_cdm

    data, _, _, files = _calibration_files(tmp_path)
    cdm = tmp_path / "cdm.json"
    argv = ["calibrate", "cdm", "--samples", str(data / "cdm_samples.csv"), "--out", str(cdm)]
    assert main(argv, console=Console(file=io.StringIO())) == 0
    items = [*files, f"calibration.cdm={json.dumps(str(cdm))}"]
    items.append("calibration.entry_axis_ref=[0.0, 0.0, 1.0]")
    cfg = load_config(SIM_TOML, items)
    assert calibration_from_files(cfg, load_cdm(cfg)).uncertainty is not None  # as written
    record = json.loads(cdm.read_text())
    record["straight_length_sd_m"] = 0.0
    cdm.write_text(json.dumps(record))
    with pytest.raises(InvalidInputError, match=r"straight_length_sd_m must be above 0"):
        calibration_from_files(cfg, load_cdm(cfg))


def test_too_few_poses_to_estimate_the_uncertainty_are_refused(tmp_path):
    """Three hand-eye pairs (6 residual dofs) gave margins a simulated cone error exceeded."""
    from tandem.config.build import UntightenedWarning, calibration_from_files, load_cdm

    _, he, _, files = _calibration_files(tmp_path)
    data = json.loads(he.read_text())
    data["poses_used"] = 3
    he.write_text(json.dumps(data))
    cfg = load_config(SIM_TOML, [*files, "calibration.entry_axis_ref=[0.0, 0.0, 1.0]"])
    with pytest.raises(
        InvalidInputError,
        match=r"handeye: the calibration used 3 poses \(poses_used\); it needs at least 4 pose",
    ):
        calibration_from_files(cfg, load_cdm(cfg))
    with pytest.raises(ConfigError, match="handeye_poses"):
        load_config(SIM_TOML, ["sim.calibration.handeye_poses=3"])
    data["poses_used"] = 15.0  # enough poses, but not a count: it said "calibrate with more"
    he.write_text(json.dumps(data))
    with pytest.raises(InvalidInputError, match=r"poses_used must be a whole number.*got 15.0$"):
        calibration_from_files(cfg, load_cdm(cfg))
    del data["poses_used"]  # a hand-made file: tightened, with a warning that says how
    he.write_text(json.dumps(data))
    with pytest.warns(UntightenedWarning, match="handeye.*carries no poses_used.*Gaussian"):
        assert calibration_from_files(cfg, load_cdm(cfg)).uncertainty.dof is None


def test_a_sphere_pivot_file_counts_its_residuals_as_the_sphere_fit_has_them(tmp_path):
    """A sphere fit has one residual per pose: 10 poses (6 dofs) are too few, as 3 pairs are.

    They were counted as the one-step fit's 3n - 6 = 24 and accepted; an unknown method is
    refused, naming the known ones.
    """
    from tandem.config.build import calibration_from_files, load_cdm

    _, _, pv, files = _calibration_files(tmp_path)
    data = json.loads(pv.read_text())
    data["method"], data["poses_used"] = "sphere", 10
    pv.write_text(json.dumps(data))
    cfg = load_config(SIM_TOML, [*files, "calibration.entry_axis_ref=[0.0, 0.0, 1.0]"])
    with pytest.raises(
        InvalidInputError,
        match=r"pivot: the calibration used 10 poses.*at least 16 poses \(sphere\)",
    ):
        calibration_from_files(cfg, load_cdm(cfg))
    data["poses_used"] = 16
    pv.write_text(json.dumps(data))
    assert calibration_from_files(cfg, load_cdm(cfg)).uncertainty.dof == 12
    data["method"] = "spherical"
    pv.write_text(json.dumps(data))
    with pytest.raises(InvalidInputError, match=r"calibration.pivot: unknown pivot method.*aos"):
        calibration_from_files(cfg, load_cdm(cfg))


def test_experiment_honours_the_time_limit_and_counts_the_time_it_simulated(tmp_path, short_path):
    """run.time_limit_s = 1: the experiment stops there (it once ran on), exit 1.

    "Simulated" is the ticks' time, not the traversal's (which never began: it printed 0 s).
    """
    js = tmp_path / "r.json"
    argv = ["experiment", "--path", str(short_path), "--set", "run.time_limit_s=1"]
    assert main([*argv, "--json", str(js)], console=Console(file=io.StringIO())) == 1
    record = json.loads(js.read_text())
    (trial,) = record["trials"]
    assert trial["stop_reason"] == "time limit of 1 s reached"
    assert record["simulated_s"] == pytest.approx(1.0, abs=0.02)


def test_real_devices_hold_the_fixtures_tightened_as_the_simulator_holds_them(
    tmp_path, monkeypatch
):
    """The same calibration files: the hardware runner's RCM, cone and wall are the simulator's.

    Before, a run on real devices used the configured fixtures untightened (the simulator
    tightened them from the same files), and ``calibration.confidence`` changed nothing.
    """
    from tandem import session as session_module
    from tandem.config.build import calibration_from_files, load_cdm, step_settings
    from tandem.control import PathState
    from tandem.runtime.runner import GoalSource

    data, _, _, files = _calibration_files(tmp_path)
    axis = json.loads((data / "truth.json").read_text())["entry_axis_ref"]
    items = [*files, f"calibration.entry_axis_ref={json.dumps(axis)}"]

    def held(fixtures):
        by_name = {f.name: f for f in fixtures}
        return (
            by_name["rcm"].radius_m,
            by_name["axis_cone"].theta_tol_rad,
            float(by_name["wall"].point @ by_name["wall"].normal),
        )

    radii = []
    for confidence in (0.9, 0.999999):
        cfg = load_config(SIM_TOML, [*items, f"calibration.confidence={confidence}"])
        sim = Session.open(cfg)
        try:
            devices = sim.runner.devices
            monkeypatch.setattr(session_module, "open_devices", lambda cfg, d=devices: d)
            calibration = calibration_from_files(cfg, load_cdm(cfg))
            runner = session_module.hardware_runner(
                cfg,
                calibration,
                GoalSource(PathState.start(np.zeros((1, 3)))),
                steps=step_settings(cfg),
                time_limit_s=None,
            )
            on_hardware, in_simulator = (
                held(runner.controller.fixtures),
                held(sim.runner.controller.fixtures),
            )
        finally:
            sim.close()
        assert on_hardware == in_simulator
        assert held(runner.supervisor.fixtures) == on_hardware  # the supervisor checks the same
        margins = calibration.margins(confidence)
        assert margins is not None
        assert on_hardware[0] == pytest.approx(cfg.fixtures.rcm_radius_mm * 1e-3 - margins.rcm_m)
        assert on_hardware[1] == pytest.approx(
            np.deg2rad(cfg.fixtures.axis_tolerance_deg) - margins.cone_rad
        )
        radii.append(on_hardware[0])
    assert radii[0] > radii[1]  # a higher confidence tightens more


def test_check_reads_a_pose_on_a_fixtures_edge_as_inside():
    """A margin of -1e-12 (a pose placed on the edge, shown -0.000) is ok; -1 µm is OUTSIDE.

    --check compared the margin with 0 exactly and exited 2 for a start the tool had placed
    itself, while the run (which allows the start pose's tolerance) accepted it.
    """
    from tandem.fixtures import HalfSpace
    from tandem.session import START_POSE_TOLERANCE, _margin_rows
    from tandem.sim.scene import default_scene

    scene = default_scene()
    kin = scene.kinematics()
    state = kin.state(np.append(np.asarray(scene.q_home)[:6], 0.002))
    n = np.array([0.0, 0.0, 1.0])
    for depth, expected in ((1e-12, "ok"), (10 * START_POSE_TOLERANCE, "OUTSIDE")):
        wall = HalfSpace(state.p_tip + depth * n, n, name="edge")
        rows: list[tuple[str, str, str]] = []
        assert _margin_rows(rows, [wall], state, "fixture {}") is (expected == "ok")
        assert rows[0][:2] == ("fixture edge", expected)


def test_a_control_rate_too_fast_for_the_simulated_servo_is_refused_naming_the_rate():
    """500 Hz in the simulator: run.rate_hz named with the simulator's highest rate (313 Hz).

    It was refused as 'servo_lag must be in [0, 0.5)', a key the user never set.
    """
    with pytest.raises(ConfigError, match=r"run\.rate_hz = 500 .* at most 313 Hz in the simulator"):
        load_config(SIM_TOML, ["run.rate_hz=500"])
    assert load_config(SIM_TOML, ["run.rate_hz=300"]).run.rate_hz == 300
    lab = load_config(LAB_TOML, ["devices.arm.series='e_series'", "run.rate_hz=500"])
    assert lab.run.rate_hz == 500  # a real arm's lag is measured, not the simulator's


@pytest.mark.parametrize(
    ("items", "named"),
    [
        (
            ["calibration.handeye='x.json'"],
            "calibration.handeye = 'x.json' set with calibration.source = 'truth'",
        ),
        (
            ["calibration.confidence=0.6"],
            "calibration.confidence = 0.6 set with calibration.source = 'truth'",
        ),
        (
            ["calibration.source='simulated'", "calibration.entry_axis_ref=[0, 0, 1]"],
            "calibration.entry_axis_ref = [0.0, 0.0, 1.0] set with calibration.source = 'simulated'",
        ),
        (  # the simulated calibrations fit their own CDM: the file reached only the path check
            ["calibration.source='simulated'", "calibration.cdm='my_cdm.json'"],
            "calibration.cdm = 'my_cdm.json' set with calibration.source = 'simulated'",
        ),
        (  # the simulated calibration runs' data, without them: ran as if not set
            ["sim.calibration.tracker_noise_mm=1.0"],
            "sim.calibration.tracker_noise_mm = 1.0 set with calibration.source = 'truth'",
        ),
    ],
)
def test_calibration_keys_the_source_does_not_read_are_refused(items, named):
    """A hand-eye file that does not exist, with the truth source, passed --check silently."""
    with pytest.raises(ConfigError) as info:
        load_config(SIM_TOML, items)
    assert named in str(info.value) and "would have no effect" in str(info.value)
    assert load_config(SIM_TOML, ["calibration.source='simulated'", "calibration.seed=3"])
    assert load_config(
        SIM_TOML, ["calibration.source='simulated'", "sim.calibration.pivot_poses=9"]
    )


def test_a_step_resolution_too_fine_for_the_speeds_is_refused():
    """64 parts of 1 µm check 0.064 mm a period: refused with a 20 mm/s teleop, named.

    A teleop at 20 mm/s (0.16 mm a period) was stopped at once. At 2 mm/s it is enough.
    """
    items = ["supervisor.step_resolution_mm=0.001"]
    with pytest.raises(ConfigError, match=r"step_resolution_mm = 0\.001 checks steps of at most"):
        load_config(SIM_TOML, [*items, "teleop.max_speed_mm_s=20"])
    assert load_config(SIM_TOML, items).supervisor.step_resolution_mm == 0.001


def test_calibration_files_in_metres_or_of_the_wrong_kind_are_refused_naming_key_and_file(
    tmp_path,
):
    """Calibration inputs that cannot be right are refused, naming the key and the file.

    A pivot in metres ran to 'completed' with 1,800 RCM violations; a pivot file given as the
    CDM model said only "format must be 'tandem-cdm-v1'"; a cup x direction along the entry axis
    was replaced by the reference frame's x without a word.
    """
    data, he, pv, files = _calibration_files(tmp_path)
    truth_file = json.loads((data / "truth.json").read_text())
    axis = f"calibration.entry_axis_ref={json.dumps(truth_file['entry_axis_ref'])}"
    pivot = json.loads(pv.read_text())
    pivot["pivot_point_mm"] = [v * 1e-3 for v in pivot["pivot_point_mm"]]
    metres = tmp_path / "pivot_m.json"
    metres.write_text(json.dumps(pivot))
    cases = [
        (
            f"calibration.pivot={json.dumps(str(metres))}",
            [f"calibration.pivot = {str(metres)!r}", "pivot_point_mm", "are these metres?"],
        ),
        (
            f"calibration.cdm={json.dumps(str(pv))}",
            [f"calibration.cdm = {str(pv)!r}", "tandem-cdm-v1", "tandem calibrate cdm"],
        ),
        (
            f"calibration.cup_x_axis_ref={json.dumps(truth_file['entry_axis_ref'])}",
            ["calibration.cup_x_axis_ref", "is parallel to the entry axis"],
        ),
    ]
    for item, words in cases:
        cfg = load_config(SIM_TOML, [*files, axis, item])
        with pytest.raises(InvalidInputError) as caught:
            Session.open(cfg)
        for w in words:
            assert w in str(caught.value)
    Session.open(load_config(SIM_TOML, [*files, axis])).close()  # the files themselves are good


@pytest.mark.parametrize(
    ("item", "words"),
    [
        ("controller.kp=true", "kp = true must be a number, not true or false"),
        ("fixtures.cable_max_mm=false", "cable_max_mm = false must be a number"),
        ("run.seed=true", "seed = true must be a number"),
        ("run.seed=9223372036854775808", "less than or equal to 9223372036854775807"),
    ],
)
def test_a_flag_is_not_a_number_and_a_seed_fits_64_bits(item, words):
    """``kp = true`` ran with kp = 1 (pydantic's lax mode); a seed of 2^63 crashed a sweep's table."""
    with pytest.raises(ConfigError, match=re.escape(words)):
        load_config(None, [item])
    assert load_config(None, ["run.seed=9223372036854775807"]).run.seed == 2**63 - 1


@pytest.mark.parametrize(
    ("item", "words"),
    [
        ("fixtures.wall_depth_mm=0.002", "probably a depth in metres given as mm"),
        ("fixtures.cable_min_mm=0.001", "probably a length in metres given as mm"),
        ("sim.truth.backlash_mm=0.0004", "probably a play in metres given as mm"),
        ("sim.tracker.latency_ms=0.015", "probably a latency in seconds given as ms"),
        ("faults.tracker_dropout_s=3", "no effect without tracker_dropout_at_s"),
    ],
)
def test_values_in_the_wrong_unit_or_without_effect_are_refused(item, words):
    """Each ran with no word (a 2 µm wall, a 0.4 µm play, a dropout length without a dropout)."""
    with pytest.raises(ConfigError, match=re.escape(words)):
        load_config(SIM_TOML, [item])
    key = item.split("=")[0]
    if key != "faults.tracker_dropout_s":  # zero is a value of its own: off, or at the hole
        load_config(SIM_TOML, [f"{key}=0"])


def test_run_refuses_a_teleop_key_that_would_have_no_effect(capsys):
    code = main(["run", "--config", str(SIM_TOML), "--check", "--set", "teleop.margin_mm=1"])
    assert code == 2
    assert "it would have no effect: tandem run follows a path" in " ".join(
        capsys.readouterr().err.split()
    )


@pytest.fixture
def on_devices(tmp_path, monkeypatch):
    """A session opened as on real devices (``Session._open_hardware``), on simulated ones."""
    from tandem import session as session_module
    from tandem.config.build import load_cdm

    data, _, _, files = _calibration_files(tmp_path)
    truth = json.loads((data / "truth.json").read_text())
    axes = [f"calibration.{k}={json.dumps(truth[k])}" for k in ("entry_axis_ref", "cup_x_axis_ref")]
    cfg = load_config(SIM_TOML, [*files, *axes, "run.path='paper2'", "run.time_limit_s=0.1"])
    sim = Session.open(cfg)
    monkeypatch.setattr(session_module, "open_devices", lambda cfg, d=sim.runner.devices: d)
    yield Session._open_hardware(cfg, load_cdm(cfg))
    sim.close()


def test_a_session_on_real_devices_builds_its_compiled_tick_before_the_first_tick(
    on_devices, monkeypatch
):
    """On real devices every hardware run stopped at its first tick: "missed the control deadline".

    The controller's compiled problem and the supervisor's step check were built (and their
    kernels loaded) on first use, inside the first tick: 40-120 ms of an 8 ms period. A session on
    real devices now builds both before the loop; nothing is built inside it.
    """
    from tandem.control.compiled.check import StepCheck
    from tandem.control.compiled.problem import CompiledProblem

    looping = []
    built: list[tuple[str, bool]] = []
    devices = on_devices.runner.devices
    pacer_begin = devices.pacer.begin

    def begin() -> float:
        looping.append(True)
        return pacer_begin()

    monkeypatch.setattr(devices.pacer, "begin", begin)
    for cls in (CompiledProblem, StepCheck):
        init = cls.__init__

        def recording(self, *args, _init=init, _name=cls.__name__, **kwargs):
            built.append((_name, bool(looping)))
            _init(self, *args, **kwargs)

        monkeypatch.setattr(cls, "__init__", recording)
    summary = on_devices.run()
    assert summary["ticks"] > 10
    assert looping
    assert ("StepCheck", False) in built
    assert all(not inside for _, inside in built), built


def test_devices_too_slow_for_the_rate_are_refused_before_anything_moves(on_devices, monkeypatch):
    """A cable drive whose reads take 6 ms leaves the 8 ms loop no time: refused, with the rate.

    (The EPOS over SDO, on a busy bus, could: every tick then missed its deadline.) --check shows
    the traffic too; fast devices pass it.
    """
    rows, ok = on_devices.check()
    (row,) = [r for r in rows if r[0] == "device traffic"]
    assert row[1] == "ok" and "of the 8 ms period" in row[2]  # (the sim tracker: no frame yet)
    cable = on_devices.runner.devices.cable
    read = cable.read
    commands: list[float] = []

    def slow_read():
        time.sleep(0.006)
        return read()

    monkeypatch.setattr(cable, "read", slow_read)
    rows, ok = on_devices.check()
    (row,) = [r for r in rows if r[0] == "device traffic"]
    assert not ok and row[1] == "TOO SLOW" and "devices.cable the slowest" in row[2]
    arm = on_devices.runner.devices.arm
    monkeypatch.setattr(arm, "command_velocity", lambda v: commands.append(float(np.abs(v).max())))
    with pytest.raises(
        InvalidInputError, match=r"lower run\.rate_hz to at most \d+ Hz; nothing moved"
    ):
        on_devices.run()
    assert commands == []  # the arm was sent nothing (its first command arms its watchdog)


def test_a_device_that_fails_while_its_traffic_is_timed_is_refused_before_anything_moves(
    on_devices, monkeypatch
):
    """A device failing while the traffic is timed is refused: nothing is sent to the arm.

    An EPOS whose set-point acknowledge timed out once latched its error, the run started, and
    its first tick sent the arm a velocity before the cable's command failed.
    """
    from tandem.hardware.interfaces import DeviceError, DeviceFault

    cable = on_devices.runner.devices.cable

    def failing(length_m: float) -> None:
        raise DeviceError("epos", DeviceFault.TIMEOUT, "no set-point acknowledge in 0.5 s")

    monkeypatch.setattr(cable, "command_length", failing)
    commands: list[float] = []
    arm = on_devices.runner.devices.arm
    monkeypatch.setattr(arm, "command_velocity", lambda v: commands.append(float(np.abs(v).max())))
    with pytest.raises(InvalidInputError, match=r"no set-point acknowledge.*nothing moved"):
        on_devices.run()
    assert commands == []


def test_a_stop_request_before_the_start_moves_nothing(on_devices, monkeypatch):
    """Ctrl-C while the devices connect: the run does not start (KeyboardInterrupt: exit 130)."""
    from tandem.runtime import signals

    commands: list[float] = []
    arm = on_devices.runner.devices.arm
    monkeypatch.setattr(arm, "command_velocity", lambda v: commands.append(float(np.abs(v).max())))
    monkeypatch.setattr(signals, "requested", lambda: "SIGINT")
    with pytest.raises(KeyboardInterrupt, match="SIGINT received"):
        on_devices.run()
    assert commands == []


def test_a_run_log_on_real_devices_counts_time_from_the_start(on_devices, monkeypatch, tmp_path):
    """ticks.csv's time_s on real devices was the host's monotonic clock (46982.998 s)."""
    import dataclasses

    import pandas as pd

    devices = on_devices.runner.devices
    begin, read = devices.pacer.begin, devices.tracker.read
    monkeypatch.setattr(devices.pacer, "begin", lambda: begin() + 46_982.0)  # the host's clock
    shifted = lambda: dataclasses.replace(read(), time_s=read().time_s + 46_982.0)  # noqa: E731
    monkeypatch.setattr(devices.tracker, "read", shifted)
    summary = on_devices.run(out_dir=tmp_path / "out")
    table = pd.read_csv(Path(summary["run_directory"]) / "ticks.csv")
    assert table["time_s"].iloc[0] == pytest.approx(0.008, abs=1e-9)
    assert np.diff(table["time_s"]).min() > 0.0
    assert table["time_s"].iloc[-1] == pytest.approx(summary["duration_s"], abs=0.01)


def test_a_number_beyond_a_float_s_range_is_shown_as_written(tmp_path):
    """1e400 reads as inf: the refusal said "controller.kp = inf", which nobody wrote."""
    with pytest.raises(ConfigError, match=r"controller\.kp = 1e400 \(beyond a float's range"):
        load_config(None, ["controller.kp=1e400"])
    f = tmp_path / "big.toml"
    f.write_text("[controller]\nkp = -1e999\n")
    with pytest.raises(ConfigError, match=r"controller\.kp = -1e999 \(beyond a float's range"):
        load_config(f)
    with pytest.raises(ConfigError, match=r"controller\.kp = inf: "):  # written as inf: as is
        load_config(None, ["controller.kp=inf"])
    assert load_config(None, ["controller.kp=0.7"]).controller.kp == 0.7


def test_an_rcm_wider_than_the_simulated_hole_leaves_room_is_warned_about():
    """15 mm in a 10 mm hole around a 6 mm CDM: the shaft could press on bone, judged by nobody."""
    from tandem.config.build import BoneNotJudgedWarning, scene_for

    with pytest.warns(BoneNotJudgedWarning, match=r"rcm_radius_mm = 15.*leaves the 6 mm CDM 2 mm"):
        scene_for(load_config(None, ["fixtures.rcm_radius_mm=15"]))
    scene_for(load_config(None, ["fixtures.rcm_radius_mm=2"]))  # the paper's: quiet (as errors)


def test_a_cable_minimum_above_zero_with_homing_names_both_keys():
    """The refusal named devices.cable's EPOSSettings.cable_min_mm, a key no file has."""
    with pytest.raises(ConfigError) as info:
        load_config(LAB_TOML, ["fixtures.cable_min_mm=1.0"])
    message = str(info.value)
    assert "fixtures.cable_min_mm = 1 must be 0" in message
    assert "devices.cable.homing = 'current_position'" in message
    cfg = load_config(LAB_TOML, ["fixtures.cable_min_mm=1.0", "devices.cable.homing='none'"])
    assert cfg.fixtures.cable_min_mm == 1.0


def test_controller_settings_that_a_run_never_uses_are_refused_or_warned_about():
    """Settings a run never uses: kd under path tracking is warned about, a model policy refused.

    kd, because one file may serve both Jacobians; on_tracker_loss = 'model', because no run
    uses it. Both changed nothing, and compare ran twins.
    """
    from tandem.config.model import NoEffectWarning

    for overrides in (
        ["controller.kd=0", "controller.jacobian='adaptive'"],
        ["controller.kd=2", "controller.tracking='path'"],
    ):
        with pytest.warns(NoEffectWarning, match="kd = .* has no effect with path tracking"):
            load_config(None, overrides)
    with pytest.raises(ConfigError, match="on_tracker_loss = 'model' has no effect"):
        load_config(None, ["controller.on_tracker_loss='model'"])
    assert load_config(None, ["controller.kd=0"]).controller.kd == 0.0  # waypoint tracking uses it


def test_a_simulated_tracker_noisier_than_the_filter_assumes_is_warned_about():
    """2 mm of noise against the filter's 0.35 mm: most frames outliers, the approach took 231 s."""
    from tandem.config.build import NoiseMismatchWarning, experiment_settings

    noisy = ["controller.jacobian='adaptive'", "sim.tracker.noise_rms_mm=2.0"]
    noisy += ["supervisor.tip_jump_mm=10", "supervisor.tracker_max_fit_error_mm=3"]
    with pytest.warns(NoiseMismatchWarning, match="controller.tracker_noise_mm = 2"):
        experiment_settings(load_config(None, noisy))
    told = experiment_settings(load_config(None, [*noisy, "controller.tracker_noise_mm=2.0"]))
    assert told.adaptive.tip.measurement_noise_m == 0.002  # (and no warning: errors here)
    experiment_settings(load_config(None, noisy[1:]))  # the static Jacobian has no filter


def test_the_adaptive_jacobians_play_bound_is_a_key_and_warned_about_with_the_static_one():
    """controller.max_play_mm bounds the play estimate; the static Jacobian has no estimate."""
    from tandem.config.build import experiment_settings
    from tandem.config.model import NoEffectWarning

    wide = ["controller.jacobian='adaptive'", "controller.max_play_mm=1.6"]
    assert experiment_settings(load_config(None, wide)).adaptive.play.max_width_m == 0.0016
    default = experiment_settings(load_config(None, wide[:1]))
    assert default.adaptive.play.max_width_m == 0.001
    with pytest.warns(NoEffectWarning, match=r"controller\.max_play_mm = 1\.6 has no effect"):
        load_config(None, wide[1:])
    with pytest.raises(ConfigError, match="max_play_mm"):
        load_config(None, ["controller.max_play_mm=0"])


def test_a_speedj_acceleration_too_low_for_the_allowed_speed_is_refused_before_connecting():
    """0.5 rad/s² (ur_rtde's default) is refused before any device connects.

    It takes 0.63 s to stop from 0.31 rad/s: the arm coasted 0.1 rad after a hold, where no
    fixture was checked.
    """
    from tandem.session import open_devices

    low = ["devices.arm.acceleration_rad_s2=0.5"]
    with pytest.raises(InvalidInputError, match=r"at least 39\.3 \(speedJ takes at most 40\)"):
        open_devices(load_config(LAB_TOML, low))
    gentle = load_config(LAB_TOML, [*low, "run.rate_hz=10", "fixtures.arm_speed_scale=0.01"])
    with pytest.raises(InvalidInputError, match=r"devices\.tracker"):  # past the arm: the ROMs
        open_devices(gentle)


def test_an_empty_run_path_is_refused_by_name(tmp_path):
    """run.path = "" was taken as the configuration's folder: "cannot read ...: a directory"."""
    config = tmp_path / "c.toml"
    config.write_text('[run]\npath = ""\n')
    with pytest.raises(ConfigError, match=r"run\.path = '': is empty"):
        load_config(config)


def test_a_ctrl_c_that_breaks_off_a_connect_is_an_interruption_not_a_bad_host(
    monkeypatch, tmp_path
):
    """ur_rtde's connect, interrupted by SIGINT, fails with "Interrupted system call".

    That DeviceError was reported as "cannot reach the UR controller" (exit 2); the operator's
    Ctrl-C is an interruption (an independent review).
    """
    import os
    import signal

    from tandem import session as session_module
    from tandem.hardware import DeviceError, DeviceFault, ur
    from tandem.runtime import signals

    def arm_connects(settings):
        os.kill(os.getpid(), signal.SIGINT)  # the handler of signals.catching sets the flag
        raise DeviceError("ur", DeviceFault.DISCONNECTED, "read: Interrupted system call")

    monkeypatch.setattr(ur, "URArm", arm_connects)
    # The flag the signal sets outlives the block: the later tests must not see it.
    monkeypatch.setitem(signals._state, "name", None)
    roms = [tmp_path / "reference.rom", tmp_path / "tip.rom"]
    for rom in roms:
        rom.write_bytes(b"NDI")
    cfg = load_config(LAB_TOML, [f"devices.tracker.romfiles={[str(r) for r in roms]!r}"])
    with signals.catching(), pytest.raises(KeyboardInterrupt, match="SIGINT received"):
        session_module.open_devices(cfg)


def test_a_simulated_calibration_fits_the_cdm_over_the_cable_range_the_run_uses():
    """``--calibrated --cable-max-mm 10`` was always refused: the simulated CDM fit covered 0-5 mm.

    Its model was valid up to 5 mm only, and the path check named "tandem.units.m_from_mm"
    rather than any setting (an independent review). The bending samples now cover the range.
    """
    from tandem.config.build import calibration_data, scene_for
    from tandem.session import sim_calibration

    assert calibration_data(load_config(None, [])).cdm_cable_max_m == 0.005
    cfg = load_config(None, ["fixtures.cable_max_mm=10", "calibration.source='simulated'"])
    assert calibration_data(cfg).cdm_cable_max_m == pytest.approx(0.010)
    calibration = sim_calibration(cfg, scene_for(cfg), default_cdm())
    assert calibration.cdm.params.cable_max_m >= 0.010


@pytest.mark.parametrize(
    ("module", "key"),
    [("canopen", "devices.cable"), ("sksurgerynditracker.nditracker", "devices.tracker")],
)
def test_a_missing_device_library_is_named_before_the_arm_connects(
    monkeypatch, tmp_path, module, key
):
    """A missing canopen was found only after the UR had connected (and uploaded its script)."""
    import sys

    from tandem import session as session_module
    from tandem.hardware import ur

    tried: list[str] = []
    monkeypatch.setattr(ur, "URArm", lambda settings: tried.append(settings.host))
    monkeypatch.setitem(sys.modules, module, None)  # import raises ImportError
    roms = [tmp_path / "reference.rom", tmp_path / "tip.rom"]
    for rom in roms:
        rom.write_bytes(b"NDI")
    cfg = load_config(LAB_TOML, [f"devices.tracker.romfiles={[str(r) for r in roms]!r}"])
    with pytest.raises(InvalidInputError, match=rf"{key}: .*pip install 'tandem\[hardware\]'"):
        session_module.open_devices(cfg)
    assert tried == []


def test_an_igtl_port_in_use_is_refused_before_any_device_connects(monkeypatch):
    """The port was bound only once every device had connected (and the EPOS had homed)."""
    import socket

    from tandem import session as session_module
    from tandem.config.build import step_settings
    from tandem.control import PathState
    from tandem.runtime.runner import GoalSource
    from tandem.sim.experiment import default_scene, true_calibration

    def connects(cfg):
        raise AssertionError("a device connected before the port was checked")

    monkeypatch.setattr(session_module, "open_devices", connects)
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        cfg = load_config(LAB_TOML, [f"igtl.port={port}"])
        with pytest.raises(InvalidInputError, match=rf"igtl\.port: .*127\.0\.0\.1:{port}"):
            session_module.hardware_runner(
                cfg,
                true_calibration(default_scene(), default_cdm()),
                GoalSource(PathState.start(np.zeros((1, 3)))),
                steps=step_settings(cfg),
                time_limit_s=None,
            )
    # A free port is bound and let go: the run binds it again.
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        free = probe.getsockname()[1]
    session_module._check_igtl_port(load_config(LAB_TOML, [f"igtl.port={free}"]))
    with socket.socket() as again:
        again.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        again.bind(("127.0.0.1", free))


def test_check_shows_the_fixtures_as_the_calibration_tightens_them():
    """The tightened fixtures were only in meta.json's in_effect (a review)."""
    session = Session.open(load_config(SIM_TOML, ["calibration.source='simulated'"]))
    try:
        rows, _ = session.check()
    finally:
        session.close()
    (row,) = [r for r in rows if r[0] == "fixtures held"]
    assert re.match(
        r"RCM radius 2 -> 0\.\d{3} mm, cone 12 -> 11\.\d{3} deg, wall 2 -> 2\.\d{3} mm", row[2]
    )
    assert "calibration.confidence = 0.999" in row[2]


def test_a_calibration_file_given_with_set_says_where_it_was_looked_for(tmp_path, monkeypatch):
    """--set calibration.handeye="../he.json" was read from the working directory, unsaid."""
    from tandem.config.build import calibration_from_files, load_cdm

    monkeypatch.chdir(tmp_path)
    sets = ["calibration.source='files'", 'calibration.handeye="../nowhere/he.json"']
    sets += ['calibration.pivot="pv.json"', "calibration.entry_axis_ref=[0, 0, 1]"]
    cfg = load_config(SIM_TOML, sets)
    with pytest.raises(InvalidInputError, match="cannot read it") as info:
        calibration_from_files(cfg, load_cdm(cfg))
    assert f"read from the working directory, {tmp_path}" in str(info.value)
