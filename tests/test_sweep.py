"""tandem sweep: the design, resuming, failure records, the table, and the process and Ray backends."""

from __future__ import annotations

import faulthandler
import json
import math
import os
import platform
import re
import signal
import socket
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest
from rich.console import Console

from tandem.cli.main import main
from tandem.config import RunConfig
from tandem.config.model import NoEffectWarning
from tandem.kinematics import default_cdm
from tandem.sim.paths import paper_path, save_path_csv
from tandem.sweep import (
    Backend,
    BackendUnavailableError,
    SweepError,
    backends,
    load_sweep,
    run_sweep,
    run_trial,
)
from tandem.sweep.design import UNREADABLE, trial_id
from tandem.sweep.results import CSV_FILE, REPORT_FILE, TABLE_FILE

ROOT = Path(__file__).resolve().parents[1]
#: Fields that hold wall-clock times or the process that ran a trial (they differ run to run).
TIMING = {"trial_wall_s", "trial_cpu_s", "worker"}
TIMING_SUMMARY = {"wall_s", "mean_solve_ms"}


@pytest.fixture(scope="module")
def tiny_csv(tmp_path_factory) -> Path:
    """The first 4 waypoints of paper2: a trial of well under a second."""
    path = tmp_path_factory.mktemp("paths") / "tiny.csv"
    save_path_csv(path, paper_path("paper2", default_cdm())[:4])
    return path


def write(folder: Path, text: str, name: str = "sweep.toml") -> Path:
    f = folder / name
    f.write_text(text)
    return f


def cli(*args: str) -> tuple[int, str]:
    console = Console(record=True, width=200)
    code = main(["sweep", *args], console=console)
    return code, console.export_text()


def comparable(record: dict) -> dict:
    """A record without its timings (the simulation itself is deterministic)."""
    out = {k: v for k, v in record.items() if k not in TIMING}
    if out.get("summary"):
        out["summary"] = {k: v for k, v in out["summary"].items() if k not in TIMING_SUMMARY}
    return out


# -- the design ---------------------------------------------------------------------------------
def test_grid_is_every_combination_of_values_paths_and_seeds(tmp_path, tiny_csv):
    """A grid runs each point of the values' product on every path with every seed, in order."""
    f = write(
        tmp_path,
        f"""
paths = ["paper1", "{tiny_csv}"]
seeds = {{start = 5, count = 2}}
[parameters]
sim.truth.backlash_mm = [0.0, 0.4]          # a TOML dotted key
"controller.jacobian" = ["static", "adaptive"]
""",
    )
    sweep = load_sweep(f)
    assert sweep.parameters == ("sim.truth.backlash_mm", "controller.jacobian")
    combos = [
        (t.parameters["sim.truth.backlash_mm"], t.parameters["controller.jacobian"], t.path, t.seed)
        for t in sweep.trials
    ]
    expected = [
        (b, j, p, s)
        for b in (0.0, 0.4)
        for j in ("static", "adaptive")
        for p in ("paper1", str(tiny_csv))
        for s in (5, 6)
    ]
    assert combos == expected
    assert [t.index for t in sweep.trials] == list(range(16))
    assert len({t.trial_id for t in sweep.trials}) == 16
    first = sweep.trials[0].config
    assert first["sim"]["truth"]["backlash_mm"] == 0.0 and first["run"]["seed"] == 5
    assert first["devices"]["arm"]["kind"] == "sim"


def test_trial_ids_are_stable_and_follow_the_settings(tmp_path, tiny_csv):
    """Ids repeat across loads and key orders, and change when a setting of the trial changes."""
    body = '"controller.kp" = [0.6, 0.8]\n"controller.kd" = [0.1, 0.2]\n'
    a = write(tmp_path, f'paths = ["{tiny_csv}"]\n[parameters]\n{body}', "a.toml")
    b = write(
        tmp_path,
        f'paths = ["{tiny_csv}"]\n[parameters]\n' + "\n".join(reversed(body.splitlines())) + "\n",
        "b.toml",
    )
    ids = [t.trial_id for t in load_sweep(a).trials]
    assert ids == [t.trial_id for t in load_sweep(a).trials]
    assert sorted(ids) == sorted(t.trial_id for t in load_sweep(b).trials)
    changed = [t.trial_id for t in load_sweep(a, ["sim.truth.backlash_mm=0.1"]).trials]
    assert not set(ids) & set(changed)


def test_trial_ids_follow_the_scoring_rules_and_the_calibration_files(tmp_path, monkeypatch):
    """Records scored by other rules, or with other calibration files, are not reused."""
    from tandem.config import load_config
    from tandem.sim import scoring
    from tandem.sweep.design import input_digests

    f = write(tmp_path, "paths = ['paper2']\n")
    ids = {t.trial_id for t in load_sweep(f).trials}
    monkeypatch.setattr(scoring, "SCORING_VERSION", scoring.SCORING_VERSION + 1)
    assert not ids & {t.trial_id for t in load_sweep(f).trials}
    monkeypatch.undo()
    handeye, pivot = tmp_path / "he.json", tmp_path / "pv.json"
    handeye.write_text("{}")
    pivot.write_text("{}")
    cfg = load_config(
        None,
        [
            "calibration.source='files'",
            f"calibration.handeye={json.dumps(str(handeye))}",
            f"calibration.pivot={json.dumps(str(pivot))}",
            "calibration.entry_axis_ref=[0, 0, 1]",
        ],
    )
    before = input_digests(cfg)
    assert set(before) == {"calibration.handeye", "calibration.pivot"}
    handeye.write_text('{"changed": 1}')
    assert input_digests(cfg)["calibration.handeye"] != before["calibration.handeye"]


def test_trial_ids_follow_what_the_files_say_not_how_they_are_written(tmp_path):
    """A trailing blank line in the path file ran every trial of it again (its bytes were hashed).

    The same waypoints written another way (trailing zeros, spaces, blank lines, CRLF) and a JSON
    file re-indented keep the ids; another value, or another waypoint order, changes them.
    """
    from tandem.sweep.design import content_digest

    rows = [[round(v, 1) for v in p] for p in (paper_path("paper2", default_cdm())[:12:4] * 1e3)]
    path = tmp_path / "p.csv"

    def lines(points, fmt="{:.1f},{:.1f},{:.1f}", head="x_mm,y_mm,z_mm", end="\n"):
        return end.join([head, *(fmt.format(*p) for p in points)]) + end

    path.write_text(lines(rows))
    f = write(tmp_path, f'paths = ["{path}"]\nseeds = [0, 1]\n')
    ids = [t.trial_id for t in load_sweep(f).trials]
    path.write_text(lines(rows, "{:.3f}, {:.2f} ,{:.4f}", "x_mm, y_mm, z_mm", "\r\n") + "\r\n")
    assert [t.trial_id for t in load_sweep(f).trials] == ids
    moved = [row[:] for row in rows]
    moved[1][2] += 0.1
    for other in (moved, rows[::-1]):  # one value; the order
        path.write_text(lines(other))
        assert not set(ids) & {t.trial_id for t in load_sweep(f).trials}, other
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text('{"x": [1, 2.5], "name": "cdm"}')
    b.write_text('{\n  "name": "cdm",\n  "x": [1, 2.5]\n}\n')
    assert content_digest(a) == content_digest(b)
    b.write_text('{"name": "cdm", "x": [1, 2.25]}')
    assert content_digest(a) != content_digest(b)
    # Neither a path file (as read) nor JSON: the bytes; a missing file: "unreadable".
    a.write_text("not json\n")
    b.write_text("not json \n")
    assert content_digest(a) != content_digest(b)
    assert content_digest(tmp_path / "missing.csv", waypoints=True) == "unreadable"
    # Odd JSON: a lone surrogate (tandem's loaders read it) and nesting beyond Python's stack.
    a.write_text('{"note": "\\ud800"}')
    b.write_text("[" * 100_000 + "]" * 100_000)
    assert len({content_digest(a), content_digest(b), content_digest(tmp_path)}) == 3


def test_random_design_is_reproducible_by_its_seed(tmp_path, tiny_csv):
    """The same random_seed draws the same points; ranges, log ranges, integers and choices hold."""
    text = f"""
paths = ["{tiny_csv}"]
design = "random"
samples = 6
random_seed = SEED
[parameters]
"sim.truth.backlash_mm" = {{low = 0.001, high = 0.8}}
"sim.tracker.noise_rms_mm" = {{low = 0.05, high = 1.0, log = true}}
"fixtures.rcm_planes" = {{low = 8, high = 32, integer = true}}
"controller.jacobian" = ["static", "adaptive"]
"""
    one = load_sweep(write(tmp_path, text.replace("SEED", "3"), "one.toml"))
    again = load_sweep(write(tmp_path, text.replace("SEED", "3"), "again.toml"))
    other = load_sweep(write(tmp_path, text.replace("SEED", "4"), "other.toml"))
    points = [t.parameters for t in one.trials]
    assert len(points) == 6
    assert points == [t.parameters for t in again.trials]
    assert [t.trial_id for t in one.trials] == [t.trial_id for t in again.trials]
    assert points != [t.parameters for t in other.trials]
    for p in points:
        assert 0.001 <= p["sim.truth.backlash_mm"] <= 0.8
        assert 0.05 <= p["sim.tracker.noise_rms_mm"] <= 1.0
        assert isinstance(p["fixtures.rcm_planes"], int) and 8 <= p["fixtures.rcm_planes"] <= 32
        assert p["controller.jacobian"] in ("static", "adaptive")


BAD = {
    "unknown run key": ('"controller.kpp" = [0.5]', ["controller.kpp", "did you mean 'kp'"]),
    "value out of range": ('"controller.kp" = [0.5, 5.0]', ["controller.kp", "5.0"]),
    "unknown choice": ('"controller.jacobian" = ["static", "sideways"]', ["controller.jacobian"]),
    "range in a grid": ('"controller.kp" = {low = 0.5, high = 1.0}', ["controller.kp", "random"]),
    "swept seed": ('"run.seed" = [1, 2]', ["run.seed", "seeds"]),
    "swept device": ('"devices.arm.kind" = ["ur_rtde"]', ["devices.arm.kind", "simulator"]),
    "empty list": ('"controller.kp" = []', ["controller.kp", "empty"]),
    "value twice": ('"controller.kp" = [0.5, 0.5]', ["controller.kp", "twice"]),
    "value twice, as int and float": ('"controller.kp" = [1, 1.0]', ["controller.kp", "twice"]),
    "a constant": ('"controller.kp" = 0.5', ["controller.kp", "list of values"]),
    "range without high": ('"controller.kp" = {low = 0.5}', ["controller.kp", "high"]),
    "typo in a range": ('"controller.kp" = {low = 0.5, hgh = 1.0}', ["controller.kp", "hgh"]),
    # A table and a key inside it: one trial's value silently replaced the other's.
    "overlapping keys": (
        '"sim.truth" = [{backlash_mm = 0.8}, {backlash_mm = 0.2}]\n"sim.truth.backlash_mm" = [0.0]',
        ["parameters.sim.truth and parameters.sim.truth.backlash_mm", "sweep one of them"],
    ),
    # run = [{seed, path}] ran the base's path and seed, labelled with the table's.
    "the run table": (
        '"run" = [{seed = 11, path = "paper1"}]',
        ["parameters.run sets run.", "which cannot be swept"],
    ),
    # Two grid points that are the same settings: one vanished, reported as "repeated draws".
    "the same point twice": (
        '"sim.truth" = [{backlash_mm = 0.4}, {}]',
        ["(sim.truth = {}) gives the same trial as", "list each once"],
    ),
}


@pytest.mark.parametrize("case", list(BAD), ids=list(BAD))
def test_bad_parameters_are_refused_naming_the_key(tmp_path, tiny_csv, case):
    """Each bad key or value is a SweepError whose message names it (nothing has run)."""
    line, words = BAD[case]
    f = write(tmp_path, f'paths = ["{tiny_csv}"]\n[parameters]\n{line}\n')
    with pytest.raises(SweepError) as e:
        load_sweep(f)
    for word in words:
        assert word in str(e.value)


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ('design = "random"\n', ["samples"]),
        ("samples = 3\n", ["samples", "random"]),
        ("random_seed = 4\n", ["random_seed is for design = 'random'"]),  # (was ignored)
        ("seeds = {count = 0}\n", ["seeds.count"]),
        ("seeds = [1, 1]\n", ["seeds", "twice"]),
        # A seed beyond 64 bits ran every trial, then crashed writing the table (no resume).
        ("seeds = [9223372036854775808]\n", ["seeds", "0..9223372036854775807"]),
        (
            "seeds = {start = 9223372036854775807, count = 2}\n",
            ["seeds", "the last seed", "above 9223372036854775807"],
        ),
        ('paths = ["nowhere.csv"]\n', ["nowhere.csv", "built-in"]),
        ('base = "missing.toml"\n', ["base", "missing.toml"]),
        ("sample = 3\n", ["sample", "unknown key"]),
        (
            'design = "random"\nsamples = 2\n[parameters]\n"x.y" = {low = 0, high = 1, log = true}\n',
            ["x.y", "low > 0"],
        ),
    ],
)
def test_bad_sweep_files_are_refused_naming_the_key(tmp_path, text, words):
    """Top-level mistakes name their key too."""
    with pytest.raises(SweepError) as e:
        load_sweep(write(tmp_path, text))
    for word in words:
        assert word in str(e.value)


@pytest.mark.parametrize(
    "params",
    [
        '"sim.truth.backlash_mm" = [0.0, 0.4]\nsim.truth.backlash_mm = [0.8]\n',
        'sim.truth.backlash_mm = [0.8]\n"sim.truth.backlash_mm" = [0.0, 0.4]\n',
        '" sim.truth.backlash_mm" = [0.0]\n[parameters.sim.truth]\nbacklash_mm = [0.8, 1.2]\n',
    ],
)
def test_a_key_written_twice_in_two_spellings_is_refused(tmp_path, tiny_csv, params):
    """A quoted and a dotted key (or a table) are two TOML keys: one list replaced the other."""
    f = write(tmp_path, f'paths = ["{tiny_csv}"]\n[parameters]\n{params}')
    with pytest.raises(SweepError, match=r"sim\.truth\.backlash_mm is given twice"):
        load_sweep(f)


@pytest.mark.parametrize(
    ("param", "words"),
    [
        # 0 is no play, and 0.001 mm the least one: a draw between was refused mid-plan, by seed.
        ('"sim.truth.backlash_mm" = {low = 0.0, high = 0.8}', ["at least 0.001 mm", "low = 0.0"]),
        # An integer setting's range without integer = true: its ends are whole numbers.
        ('"fixtures.rcm_planes" = {low = 8, high = 32}', ["valid integer", "integer = true"]),
        # One integer in the range: "has no effect" blamed the key (a review).
        (
            '"controller.kp" = {low = 0.3, high = 1.0, integer = true}',
            ["only 1 lies in 0.3..1", "widen the range, or leave integer out"],
        ),
    ],
)
def test_a_range_whose_inside_the_setting_refuses_is_refused_whatever_the_seed(
    tmp_path, tiny_csv, param, words
):
    """Checked at its ends only, such a range planned with some seeds and was refused with others."""
    for seed in (1, 35):
        text = (
            f'paths = ["{tiny_csv}"]\ndesign = "random"\nsamples = 2\nrandom_seed = {seed}\n'
            f"[parameters]\n{param}\n"
        )
        with pytest.raises(SweepError) as e:
            load_sweep(write(tmp_path, text))
        for word in words:
            assert word in str(e.value)


def test_a_draw_rounded_for_the_table_stays_within_its_range(tmp_path, tiny_csv):
    """Rounded to 6 significant digits, draws of a narrow range fell outside [low, high]."""
    low, high = 0.1234561, 0.1234569
    f = write(
        tmp_path,
        f'paths = ["{tiny_csv}"]\ndesign = "random"\nsamples = 40\n[parameters]\n'
        f'"sim.truth.backlash_mm" = {{low = {low}, high = {high}}}\n',
    )
    drawn = [t.parameters["sim.truth.backlash_mm"] for t in load_sweep(f).trials]
    assert drawn and all(low <= v <= high for v in drawn), drawn


@pytest.mark.parametrize("key", ["calibration.confidence", "calibration.seed"])
def test_a_sweep_may_cross_the_calibration_source_with_a_key_one_source_reads(
    tmp_path, tiny_csv, key, capsys
):
    """A sweep may cross calibration.source with a key only the simulated calibration reads.

    One configuration that sets it with the truth source is refused, but a sweep's trials may
    differ in both. The truth source's trials ran once per value of the key, identically (and
    counted as that many trials in the table): each now runs once, and the plan says so.
    """
    values = {"calibration.confidence": "[0.99, 0.999]", "calibration.seed": "[1, 2]"}[key]
    f = write(
        tmp_path,
        f'paths = ["{tiny_csv}"]\nseeds = [0, 1]\n[parameters]\n'
        f'"calibration.source" = ["truth", "simulated"]\n"{key}" = {values}\n',
        "cross.toml",
    )
    sweep = load_sweep(f)
    sources = [t.parameters["calibration.source"] for t in sweep.trials]
    assert sources.count("truth") == 2 and sources.count("simulated") == 4  # x 2 seeds
    assert sweep.duplicates == 2
    assert len({t.trial_id for t in sweep.trials}) == 6
    # The truth source's trials are those of a sweep that does not set the key at all.
    g = write(
        tmp_path,
        f'paths = ["{tiny_csv}"]\nseeds = [0, 1]\n[parameters]\n"calibration.source" = ["truth"]\n',
        "truth.toml",
    )
    truth = {t.trial_id for t in sweep.trials if t.parameters["calibration.source"] == "truth"}
    assert truth == {t.trial_id for t in load_sweep(g).trials}
    code, text = cli("--config", str(f), "--dry-run")
    assert code == 0
    shown = " ".join(text.split())
    assert "6 trials (2 repeated trials run once: a draw again, or settings that change" in shown
    assert "calibration keys their calibration.source does not read" in shown


def test_a_cdm_file_keeps_its_simulated_calibrations_trials_apart(tmp_path):
    """The simulated source's trials of two CDM files were merged: the second never ran.

    Its controller gets the fitted CDM, but the simulator's true CDM and paper2's waypoints are
    the file's (the merged trial's waypoints differed by 1.7 mm, its error and margins too).
    """
    standin = json.loads((ROOT / "src/tandem/kinematics/data/cdm_standin.json").read_text())
    standin["x_bernstein_m"] = [1.08 * v for v in standin["x_bernstein_m"]]
    cdm = tmp_path / "cdm.json"
    cdm.write_text(json.dumps(standin))
    f = write(
        tmp_path,
        'paths = ["paper2"]\n[parameters]\n"calibration.source" = ["simulated", "truth"]\n'
        f'"calibration.cdm" = ["standin", {json.dumps(str(cdm))}]\n',
    )
    sweep = load_sweep(f)
    assert len(sweep.trials) == 4 and sweep.duplicates == 0
    assert len({t.trial_id for t in sweep.trials}) == 4


#: Per base (a calibration.source, or path tracking), a value for each key its trials' id
#: leaves out (effective_config).
UNREAD = {
    "truth": {
        # The static Jacobian (the default) reads none of the adaptive one's; auto is waypoint.
        "controller.tracker_noise_mm": 0.9,
        "controller.max_play_mm": 2.0,
        "controller.tracking": "waypoint",
        "calibration.seed": 7,
        "calibration.confidence": 0.9,
        "calibration.handeye": "no-such-handeye.json",  # read, it would fail the trial
        "calibration.pivot": "no-such-pivot.json",
        "calibration.entry_axis_ref": [0.1, 0.0, 1.0],
        "calibration.cup_x_axis_ref": [1.0, 0.1, 0.0],
        "sim.calibration.tracker_noise_mm": 0.9,
        "sim.calibration.pivot_poses": 40,
    },
    "simulated": {
        "calibration.handeye": "no-such-handeye.json",
        "calibration.pivot": "no-such-pivot.json",
        "calibration.entry_axis_ref": [0.1, 0.0, 1.0],
        "calibration.cup_x_axis_ref": [1.0, 0.1, 0.0],
    },
    "path tracking": {"controller.kd": 0.5, "controller.tracking": "path"},
}
#: The settings of each base of UNREAD.
BASES = {
    "truth": ["calibration.source='truth'"],
    "simulated": ["calibration.source='simulated'"],
    "path tracking": ["controller.jacobian='adaptive'"],  # auto: path tracking
}


@pytest.mark.parametrize("source", list(UNREAD))
def test_the_keys_a_trials_id_leaves_out_change_nothing_it_runs(tiny_csv, source):
    """Trials that share an id run once: each key the id leaves out must change nothing.

    Each such key at another value gives the same id and the same record, timings aside; a key
    that the trial did read (a calibration file, the CDM) would change the record or fail it.
    """
    from tandem.config import RunConfig, load_config
    from tandem.sweep.design import TrialSpec, effective_config, input_digests, trial_id

    base = load_config(None, [f"run.path={json.dumps(str(tiny_csv))}", *BASES[source]])

    def trial(config: dict) -> tuple[str, dict]:
        with warnings.catch_warnings():  # (a key without effect warns of it, as in a run)
            warnings.simplefilter("ignore", NoEffectWarning)
            cfg = RunConfig.model_validate(config)
            used = effective_config(cfg)
            tid = trial_id(used, input_digests(used))
            record = run_trial(TrialSpec(tid, 0, str(tiny_csv), 0, {}, config))
        assert record["status"] == "completed", record["error"]
        said = record["warnings"]  # (the key's own warning that it has no effect differs)
        record["warnings"] = [w for w in said if not re.search(r" has no effect (with|in)", w)]
        return tid, comparable(record)

    first = trial(base.model_dump(mode="json"))
    for key, value in UNREAD[source].items():
        config = base.model_dump(mode="json")
        *tables, name = key.split(".")
        section = config
        for table in tables:
            section = section[table]
        assert section[name] != value
        section[name] = value
        tid, record = trial(config)
        assert tid == first[0], key
        assert {**record, "config": None} == {**first[1], "config": None}, key


def test_a_grid_point_written_twice_is_refused_after_one_that_repeats_another(tmp_path, tiny_csv):
    """A point written twice passed where the first of them repeated an earlier trial."""
    f = write(
        tmp_path,
        f'paths = ["{tiny_csv}"]\n[parameters]\n"calibration" = [\n'
        '  {source = "truth", seed = 1}, {source = "truth", seed = 2},\n'
        '  {source = "truth", seed = 2, confidence = 0.999},\n'  # the default: the same again
        '  {source = "simulated", seed = 1},\n]\n',
    )
    with pytest.raises(SweepError, match=r"gives the same trial as .*written twice"):
        load_sweep(f)


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ('seeds = ["1", 2]\n', ["seeds.0 = '1'", "integer"]),
        ("seeds = [1.0]\n", ["seeds.0 = 1.0", "integer"]),
        ('seeds = {start = "1", count = 2}\n', ["seeds.start = '1'", "integer"]),
        ("seeds = {count = 2.0}\n", ["seeds.count = 2.0", "integer"]),
        ('design = "random"\nsamples = "5"\n', ["samples = '5'", "integer"]),
        ('design = "random"\nsamples = 2\nrandom_seed = "3"\n', ["random_seed = '3'"]),
        (
            'design = "random"\nsamples = 2\n[parameters]\n'
            '"controller.kp" = {low = 0.5, high = 1.0, log = "yes"}\n',
            ["controller.kp.log = 'yes'", "boolean"],
        ),
        (
            'design = "random"\nsamples = 2\n[parameters]\n'
            '"fixtures.rcm_planes" = {low = 8, high = 32, integer = 1}\n',
            ["fixtures.rcm_planes.integer = 1", "boolean"],
        ),
    ],
)
def test_sweep_file_numbers_and_flags_are_not_coerced_from_text(tmp_path, tiny_csv, text, words):
    """A sweep file's seeds = ["1", 2.0], samples = "5" or log = "yes" ran as 1, 2, 5 and true.

    The run configuration refuses run.seed = "1" ("not text: write it without quotes"); the
    sweep file's own numbers and flags are taken as written too.
    """
    f = write(tmp_path, f'paths = ["{tiny_csv}"]\n{text}')
    with pytest.raises(SweepError) as e:
        load_sweep(f)
    for word in words:
        assert word in str(e.value)


@pytest.mark.parametrize("text", ["seeds = 3", 'seeds = "3"', "seeds = true"])
def test_seeds_neither_a_list_nor_a_range_are_refused_saying_what_they_take(tmp_path, text):
    """A file's seeds = 3 was refused with an empty message: both members of the union were left out."""
    f = write(tmp_path, f'paths = ["paper1"]\n{text}\n')
    with pytest.raises(SweepError, match=r"seeds = .*: give a list of seeds.*\{start = 0"):
        load_sweep(f)


@pytest.mark.parametrize(
    ("parameters", "overrides", "words"),
    [
        ('"calibration.seed" = [1, 2]', [], ["calibration.seed = 1", "'truth'"]),
        # the default value in one trial: still no trial reads it
        ('"calibration.confidence" = [0.999, 0.99]', [], ["calibration.confidence = 0.99 has"]),
        ('"controller.kp" = [0.5, 1.0]', ["calibration.seed=3"], ["calibration.seed = 3"]),
        (  # read by the simulated calibrations only
            '"sim.calibration.tracker_noise_mm" = [0.5, 0.7]',
            [],
            ["sim.calibration.tracker_noise_mm = 0.5", "'truth'"],
        ),
        (
            '"calibration.source" = ["truth", "files"]\n"calibration.seed" = [1, 2]',
            ["calibration.handeye=h.json", "calibration.pivot=p.json"]
            + ["calibration.entry_axis_ref=[0, 0, 1]"],
            ["calibration.seed = 1", "'files' or 'truth'"],
        ),
    ],
)
def test_a_calibration_key_no_trial_reads_is_refused(
    tmp_path, tiny_csv, parameters, overrides, words
):
    """Swept calibration.seed with the truth source ran identical trials under other names.

    One configuration that sets it so is refused; a sweep, when no trial's source reads it.
    """
    for name in ("h.json", "p.json"):
        (tmp_path / name).write_text("{}")
    f = write(tmp_path, f'paths = ["{tiny_csv}"]\n[parameters]\n{parameters}\n', "unread.toml")
    cwd = Path.cwd()
    os.chdir(tmp_path)
    try:
        with pytest.raises(SweepError) as e:
            load_sweep(f, overrides)
    finally:
        os.chdir(cwd)
    for word in [*words, "has no effect in any trial"]:
        assert word in str(e.value)


def test_a_set_calibration_key_that_every_swept_source_reads_is_accepted(tmp_path, tiny_csv):
    """--set calibration.seed=3 with every trial's source swept to simulated was refused.

    The base configuration (source truth) does not read the seed; the trials do.
    """
    f = write(
        tmp_path,
        f'paths = ["{tiny_csv}"]\n[parameters]\n"calibration.source" = ["simulated"]\n',
        "sim.toml",
    )
    sweep = load_sweep(f, ["calibration.seed=3"])
    assert [t.config["calibration"]["seed"] for t in sweep.trials] == [3]


@pytest.mark.parametrize(
    ("line", "words"),
    [
        ('"controller.kp.x" = [1]', ["sweep.toml [parameters]: controller.kp.x=1", "not a table"]),
        ('"controller..kp" = [1]', ["sweep.toml [parameters]: key 'controller..kp'"]),
    ],
)
def test_a_bad_swept_key_is_named_as_the_sweep_file_s(tmp_path, tiny_csv, line, words):
    """A bad key in [parameters] was reported as "--set ...", an option the user never gave."""
    f = write(tmp_path, f'paths = ["{tiny_csv}"]\n[parameters]\n{line}\n')
    with pytest.raises(SweepError) as e:
        load_sweep(f)
    assert "--set" not in str(e.value)
    for word in words:
        assert word in str(e.value)


def test_a_values_table_is_a_list_of_values(tmp_path, tiny_csv):
    """{values = [...]} (a parameter's key, listed as known) was read as a key named values."""
    f = write(
        tmp_path,
        f'paths = ["{tiny_csv}"]\n[parameters]\n"controller.kp" = {{values = [0.5, 1.0]}}\n',
    )
    assert [t.parameters["controller.kp"] for t in load_sweep(f).trials] == [0.5, 1.0]


@pytest.mark.parametrize("name", ["", "."])
def test_a_path_naming_a_folder_says_so(tmp_path, name):
    """A sweep file's paths = [""] named its folder, and the refusal said it did not exist."""
    f = write(tmp_path, f'paths = ["{name}"]\n')
    with pytest.raises(
        SweepError, match=rf"nor a file \({re.escape(str(tmp_path))}.* is a directory"
    ):
        load_sweep(f)


def test_a_path_listed_twice_is_refused(tiny_csv):
    """The same file twice (once relative, once absolute) ran as one path's trials, merged."""
    f = write(tiny_csv.parent, f'paths = ["{tiny_csv.name}", "{tiny_csv}"]\n', "twice.toml")
    with pytest.raises(SweepError, match="listed twice"):
        load_sweep(f)


def test_the_default_out_is_under_runs_without_a_second_sweep_prefix():
    """runs/ is where make demo writes (and git ignores); sweep-small.toml gave sweep-sweep-small."""
    from tandem.cli.sweep_cmd import default_out

    assert default_out("sweep-small") == Path("runs/sweep-small")
    assert default_out("noise") == Path("runs/sweep-noise")


def test_bad_input_exits_2_before_anything_runs(tmp_path, tiny_csv, capsys):
    """The command refuses a bad sweep with exit status 2 and creates no output directory."""
    f = write(tmp_path, f'paths = ["{tiny_csv}"]\n[parameters]\n"controller.kpp" = [0.5]\n')
    out = tmp_path / "out"
    code, _ = cli("--config", str(f), "--out", str(out))
    assert code == 2
    assert "controller.kpp" in capsys.readouterr().err
    assert not out.exists()
    good = write(tmp_path, f'paths = ["{tiny_csv}"]\n', "good.toml")
    assert (
        cli("--config", str(good), "--out", str(out), "--address", "auto", "--backend", "process")[
            0
        ]
        == 2
    )
    assert not out.exists()


def test_a_ray_address_nothing_answers_at_is_refused_at_once(tmp_path, tiny_csv, capsys):
    """No head at --address: exit 2 naming it, and no --out.

    ray.init retried it for ever, deaf to Ctrl-C and SIGTERM (the usual "forgot ray start").
    """
    with socket.socket() as s:  # a port nothing listens on: bound, then closed
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    good = write(tmp_path, f'paths = ["{tiny_csv}"]\n', "good.toml")
    out = tmp_path / "out"
    started = time.monotonic()
    code, _ = cli("--config", str(good), "--out", str(out), "--address", f"127.0.0.1:{port}")
    assert code == 2 and time.monotonic() - started < 30
    err = " ".join(capsys.readouterr().err.split())
    assert f"nothing answers at 127.0.0.1:{port}" in err and "ray start --head" in err
    assert not out.exists()


def test_a_ray_address_where_a_web_server_answers_is_refused_at_once(tmp_path, tiny_csv, capsys):
    """A live port that is not Ray's: ray.init retried it for ever, deaf to Ctrl-C."""
    import http.server
    import threading

    server = http.server.HTTPServer(("127.0.0.1", 0), http.server.BaseHTTPRequestHandler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    port = server.server_address[1]
    try:
        good = write(tmp_path, f'paths = ["{tiny_csv}"]\n', "good.toml")
        out = tmp_path / "out"
        started = time.monotonic()
        code, _ = cli("--config", str(good), "--out", str(out), "--address", f"127.0.0.1:{port}")
    finally:
        server.shutdown()
        server.server_close()
    assert code == 2 and time.monotonic() - started < 30
    err = " ".join(capsys.readouterr().err.split())
    assert f"something answers at 127.0.0.1:{port}, but not a Ray cluster" in err
    assert not out.exists()


def test_the_grpc_probe_knows_an_http2_server_from_a_silent_one():
    """SETTINGS in answer to the preface (as Ray's gRPC servers send) passes; silence does not."""
    from tandem.sweep.backends import _speaks_http2

    for reply, expected in ((b"\x00\x00\x18\x04\x00\x00\x00\x00\x00", True), (b"", False)):
        a, b = socket.socketpair()
        b.settimeout(1.0)
        with a, b:
            if reply:
                a.sendall(reply)
            else:
                a.shutdown(socket.SHUT_WR)
            assert _speaks_http2(b) is expected


@pytest.mark.parametrize(
    ("rows", "words"),
    [
        (["x_mm,y_mm,z_mm", "1,2,30", "1,abc,31"], "line 3"),  # malformed
        (["x_mm,y_mm,z_mm", "30,9,36.7", "6,10,45"], "2 of 2 waypoints lie outside"),
    ],
)
def test_a_path_no_trial_can_run_is_refused_before_anything_runs(tmp_path, tiny_csv, rows, words):
    """A malformed or unreachable path file: exit 2 at planning (--dry-run too), nothing ran."""
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(rows) + "\n")
    f = write(
        tmp_path,
        f'paths = ["{tiny_csv}", "{bad}"]\nseeds = [0, 1]\n'
        '[parameters]\n"controller.jacobian" = ["static", "adaptive"]\n',
    )
    with pytest.raises(SweepError, match=rf"no trial of path {bad} can run.*{words}"):
        load_sweep(f)
    out = tmp_path / "out"
    assert cli("--config", str(f), "--dry-run")[0] == 2
    assert cli("--config", str(f), "--out", str(out))[0] == 2
    assert not out.exists()


def test_a_dry_run_refuses_an_out_the_run_would_refuse(tmp_path, tiny_csv, capsys):
    """--dry-run --out FILE used to exit 0, and the run then refused the file."""
    f = write(tmp_path, f'paths = ["{tiny_csv}"]\nseeds = [0]\n')
    a_file = tmp_path / "afile"
    a_file.write_text("x")
    assert cli("--config", str(f), "--dry-run", "--out", str(a_file))[0] == 2
    assert "exists and is not a directory" in " ".join(capsys.readouterr().err.split())
    code, _ = cli("--config", str(f), "--dry-run", "--out", str(tmp_path / "new"))
    assert code == 0 and not (tmp_path / "new").exists()  # (checked; nothing made)


def test_the_summarys_errors_are_averaged_over_the_completed_trials_only(tmp_path, tiny_csv):
    """A trial stopped by its time limit scored part of the path: it is not averaged in."""
    f = write(
        tmp_path,
        f'paths = ["{tiny_csv}"]\nseeds = [0]\n[parameters]\n"run.time_limit_s" = [3.0, 60.0]\n',
    )
    out = tmp_path / "out"
    code, text = cli("--config", str(f), "--out", str(out), "--backend", "serial")
    assert code == 1  # (one trial stopped)
    trials = [json.loads(p.read_text()) for p in (out / "trials").glob("*.json")]
    records = {r["status"]: r["summary"] for r in trials}
    assert set(records) == {"completed", "stopped"}
    done = records["completed"]["true_mean_error_mm"]
    assert done != pytest.approx(records["stopped"]["true_mean_error_mm"], abs=5e-4)
    (row,) = [line for line in text.splitlines() if "true mean error" in line]
    assert "mean over completed trials" in row and f"{done:.3f}" in row


def test_the_shipped_examples_plan():
    """sweep-small.toml is at most 8 trials of the short path; sweep-backlash.toml is 72."""
    small = load_sweep(ROOT / "examples" / "sweep-small.toml")
    assert 1 <= len(small.trials) <= 8
    assert {t.config["run"]["path"] for t in small.trials} == {
        str(ROOT / "examples" / "short-path.csv")
    }
    assert len(load_sweep(ROOT / "examples" / "sweep-backlash.toml").trials) == 72


# -- running ------------------------------------------------------------------------------------
EXECUTED: list[str] = []


def counting_trial(spec):
    """run_trial, counted (the serial backend runs it in this process)."""
    EXECUTED.append(spec.trial_id)
    return run_trial(spec)


@pytest.fixture(scope="module")
def three(tmp_path_factory, tiny_csv):
    """A 3-trial sweep whose third trial fails when it is built (an unreachable path)."""
    folder = tmp_path_factory.mktemp("three")
    f = write(
        folder,
        f"""
paths = ["{tiny_csv}"]
seeds = [0]
[parameters]
"fixtures.wall_depth_mm" = [2.0, 3.0, 9.5]   # 9.5 mm: every waypoint is out of reach
""",
    )
    out = folder / "out"
    code, text = cli("--config", str(f), "--out", str(out), "--backend", "serial")
    return {"file": f, "out": out, "code": code, "text": text, "sweep": load_sweep(f)}


def test_a_failing_trial_is_recorded_and_the_others_complete(three):
    """The failure is a record with its error; the sweep goes on; exit status 1 names the trial."""
    assert three["code"] == 1
    bad = next(t for t in three["sweep"].trials if t.parameters["fixtures.wall_depth_mm"] == 9.5)
    assert f"failed: {bad.trial_id}" in three["text"]
    records = {
        t.trial_id: json.loads((three["out"] / "trials" / f"{t.trial_id}.json").read_text())
        for t in three["sweep"].trials
    }
    assert records[bad.trial_id]["status"] == "failed"
    assert records[bad.trial_id]["error_type"] == "InvalidInputError"
    assert "outside the reachable workspace" in records[bad.trial_id]["error"]
    assert records[bad.trial_id]["summary"] is None
    others = [r for tid, r in records.items() if tid != bad.trial_id]
    assert [r["status"] for r in others] == ["completed", "completed"]
    assert all(r["summary"]["waypoints_reached"] == 4 for r in others)
    page = (three["out"] / REPORT_FILE).read_text()
    assert bad.trial_id in page and "data:image/png;base64," in page


def test_the_table_has_one_row_per_trial_and_parquet_and_csv_agree(three):
    """Leading columns, each parameter, the status and the flattened summary; both files alike."""
    pq = pytest.importorskip("pyarrow.parquet", reason="pyarrow is not installed")
    import pyarrow.csv as pacsv

    table = pq.read_table(three["out"] / TABLE_FILE)
    assert table.num_rows == 3
    names = table.column_names
    assert names[:4] == ["trial_id", "path", "seed", "fixtures.wall_depth_mm"]
    for col in (
        "status",
        "error_type",
        "error",
        "trial_wall_s",
        "true_mean_error_mm",
        "true_max_error_mm",
        "mean_error_mm",
        "waypoints_reached",
        "constraint_violations",
        "fixture_active_ticks.rcm",
        "violation_kinds.rcm",
        "fixture_min_true_margin.rcm_mm",
        "statuses.solved",
    ):
        assert col in names, col
    rows = table.to_pylist()
    assert [r["trial_id"] for r in rows] == [t.trial_id for t in three["sweep"].trials]
    assert [r["status"] for r in rows] == ["completed", "completed", "failed"]
    assert rows[2]["error_type"] == "InvalidInputError" and rows[2]["true_mean_error_mm"] is None
    from tandem import __version__

    assert {r["tandem_version"] for r in rows} == {__version__}  # the failed trial's too
    assert table.schema.field("fixtures.wall_depth_mm").type == "double"
    csv = pacsv.read_csv(
        three["out"] / CSV_FILE,
        convert_options=pacsv.ConvertOptions(column_types=table.schema, strings_can_be_null=True),
    )
    assert csv.column_names == names
    for a, b in zip(csv.to_pylist(), rows, strict=True):
        for k in names:
            same = a[k] == b[k] or (
                isinstance(a[k], float)
                and isinstance(b[k], float)
                and math.isnan(a[k])
                and math.isnan(b[k])
            )
            assert same, (k, a[k], b[k])


def test_a_rerun_runs_only_the_missing_trials(tmp_path, tiny_csv):
    """Delete one trial's JSON: the rerun runs that trial alone and keeps the other records."""
    f = write(tmp_path, f'paths = ["{tiny_csv}"]\nseeds = [0, 1, 2]\n')
    sweep = load_sweep(f)
    out = tmp_path / "out"
    EXECUTED.clear()
    first = run_sweep(sweep, out, backend=Backend.SERIAL, fn=counting_trial, report=False)
    assert sorted(EXECUTED) == sorted(t.trial_id for t in sweep.trials)
    assert len(first.records) == 3 and not first.skipped
    gone = sweep.trials[1].trial_id
    (out / "trials" / f"{gone}.json").unlink()
    EXECUTED.clear()
    second = run_sweep(load_sweep(f), out, backend=Backend.SERIAL, fn=counting_trial, report=False)
    assert [gone] == EXECUTED
    assert second.ran == [gone] and sorted(second.skipped) == sorted(set(first.ran) - {gone})
    assert [comparable(r) for r in second.records] == [comparable(r) for r in first.records]
    EXECUTED.clear()
    run_sweep(load_sweep(f), out, backend=Backend.SERIAL, fn=counting_trial, report=False)
    assert EXECUTED == []


def test_a_sweep_folder_moved_or_copied_keeps_its_trials(tmp_path, tiny_csv):
    """A sweep file beside its path CSV, the folder renamed: the rerun runs nothing.

    Trial ids hashed the CSV's absolute name, so the moved sweep was refused as another
    sweep's (and a copy into a new --out ran every trial again, under new ids).
    """
    folder = tmp_path / "study"
    folder.mkdir()
    (folder / "p.csv").write_bytes(tiny_csv.read_bytes())
    default_cdm().params.save(folder / "cdm.json")
    write(
        folder,
        'paths = ["p.csv"]\nseeds = [0, 1]\n[parameters]\n'
        '"calibration.cdm" = ["standin", "cdm.json"]\n',
    )
    out = tmp_path / "out"
    EXECUTED.clear()
    first = run_sweep(
        load_sweep(folder / "sweep.toml"),
        out,
        backend=Backend.SERIAL,
        fn=counting_trial,
        report=False,
    )
    assert len(first.ran) == 4
    moved = folder.rename(tmp_path / "study-renamed")
    again = load_sweep(moved / "sweep.toml")
    assert [t.trial_id for t in again.trials] == first.ran
    assert all(str(moved) in t.config["run"]["path"] for t in again.trials)  # runs the new files
    EXECUTED.clear()
    second = run_sweep(again, out, backend=Backend.SERIAL, fn=counting_trial, report=False)
    assert EXECUTED == [] and sorted(second.skipped) == sorted(first.ran)
    # Another file's content is another trial; a missing file keeps its name in the id.
    save_path_csv(moved / "p.csv", paper_path("paper2", default_cdm())[1:5])
    assert not {t.trial_id for t in load_sweep(moved / "sweep.toml").trials} & set(first.ran)
    config = again.trials[0].config
    gone = {**config, "run": {**config["run"], "path": str(moved / "elsewhere.csv")}}
    missing = [
        trial_id(RunConfig.model_validate(c), {"run.path": UNREADABLE}) for c in (config, gone)
    ]
    assert missing[0] != missing[1]


def test_a_path_file_whose_waypoints_changed_is_run_again(tmp_path):
    """The same file name with other waypoints: new trial ids, and a rerun runs them.

    The records of the old waypoints are not reused (the rerun once said "nothing to run").
    """
    path = tmp_path / "p.csv"
    save_path_csv(path, paper_path("paper2", default_cdm())[:4])
    f = write(tmp_path, f'paths = ["{path}"]\nseeds = [0, 1]\n')
    out = tmp_path / "out"
    EXECUTED.clear()
    first = run_sweep(load_sweep(f), out, backend=Backend.SERIAL, fn=counting_trial, report=False)
    assert len(first.ran) == 2
    EXECUTED.clear()
    run_sweep(load_sweep(f), out, backend=Backend.SERIAL, fn=counting_trial, report=False)
    assert EXECUTED == []  # unchanged: nothing to run
    save_path_csv(path, paper_path("paper2", default_cdm())[2:6])
    again = load_sweep(f)
    assert not {t.trial_id for t in again.trials} & set(first.ran)
    run_sweep(again, out, backend=Backend.SERIAL, fn=counting_trial, report=False)
    assert sorted(EXECUTED) == sorted(t.trial_id for t in again.trials)


def test_an_out_that_cannot_hold_a_sweep_is_refused_before_anything_is_printed(
    tmp_path, tiny_csv, capsys
):
    """A file, or a folder with other things in it: exit 2, no header, nothing created."""
    f = write(tmp_path, f'paths = ["{tiny_csv}"]\nseeds = [0]\n', "s.toml")
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    for out, message in [
        (a_file, "exists and is not a directory"),
        (a_file / "sub", "is not a writable folder"),
        (other, "is not empty and is not a sweep directory"),
    ]:
        code, printed = cli("--config", str(f), "--out", str(out), "--backend", "serial")
        assert code == 2
        assert message in " ".join(capsys.readouterr().err.split())
        assert printed == ""
    assert sorted(p.name for p in other.iterdir()) == ["notes.txt"]
    assert a_file.read_text() == "x"


def test_a_resume_that_forgets_the_set_items_is_refused_before_it_runs(tmp_path, tiny_csv, capsys):
    """The same file without its --set ran all its trials anew beside the first run's (a review).

    With the same --set items it resumes; a sweep file whose trials changed (no --set) still
    runs there.
    """
    f = write(tmp_path, f'paths = ["{tiny_csv}"]\nseeds = [0]\n', "s.toml")
    out = tmp_path / "out"
    base = ["--config", str(f), "--out", str(out), "--backend", "serial"]
    assert cli(*base, "--set", "controller.kp=0.7")[0] == 0
    before = sorted(p.name for p in (out / "trials").iterdir())
    code, printed = cli(*base)
    assert code == 2 and printed == ""
    said = " ".join(capsys.readouterr().err.split())
    assert "holds this sweep file's trials run with --set controller.kp=0.7" in said
    assert "this run's, with no --set" in said
    assert sorted(p.name for p in (out / "trials").iterdir()) == before
    assert cli(*base, "--set", "controller.kp=0.8")[0] == 2  # other values: refused too
    assert cli(*base, "--set", "controller.kp=0.7")[0] == 0  # the same: resumes, nothing to run
    assert sorted(p.name for p in (out / "trials").iterdir()) == before


def test_another_sweep_file_into_the_same_out_is_refused_before_it_runs(tmp_path, tiny_csv, capsys):
    """Its table, page and manifest would replace the first sweep's: exit 2, nothing written.

    A sweep file that shares trials with the first (a renamed or extended copy) resumes there.
    """
    first = write(tmp_path, f'paths = ["{tiny_csv}"]\nseeds = [0]\n', "first.toml")
    second = write(tmp_path, f'paths = ["{tiny_csv}"]\nseeds = [1]\n', "second.toml")
    out = tmp_path / "out"
    assert cli("--config", str(first), "--out", str(out), "--backend", "serial")[0] == 0
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    code, printed = cli("--config", str(second), "--out", str(out), "--backend", "serial")
    assert code == 2
    assert "holds the results of another sweep file" in " ".join(capsys.readouterr().err.split())
    assert printed == ""  # refused before the plan's header and the progress bar
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before
    assert len(list((out / "trials").iterdir())) == 1
    assert cli("--config", str(first), "--out", str(out), "--backend", "serial")[0] == 0  # resumes
    # A copy that extends the first (its seed 0 is the same trial) resumes there.
    extended = write(tmp_path, f'paths = ["{tiny_csv}"]\nseeds = [0, 1]\n', "more.toml")
    EXECUTED.clear()
    sweep = load_sweep(extended)
    run_sweep(sweep, out, backend=Backend.SERIAL, fn=counting_trial, report=False)
    assert [sweep.trials[1].trial_id] == EXECUTED


def test_a_sweep_run_with_set_records_it_and_counts_the_trials_it_left_aside(tmp_path, tiny_csv):
    """--set is in sweep.json and on the page; an earlier run's trials in --out are counted.

    (The same file with other --set items into that --out is refused: a resume that forgot them.)
    """
    f = write(tmp_path, f'paths = ["{tiny_csv}"]\nseeds = [0, 1]\n')
    out = tmp_path / "out"
    changed = load_sweep(f, ["sim.truth.backlash_mm=0.8"])
    first = run_sweep(changed, out, backend=Backend.SERIAL, fn=counting_trial)
    assert first.others == 0 and first.sweep.overrides == ("sim.truth.backlash_mm=0.8",)
    manifest = json.loads((out / "sweep.json").read_text())
    assert manifest["overrides"] == ["sim.truth.backlash_mm=0.8"]
    assert "sim.truth.backlash_mm=0.8" in (out / REPORT_FILE).read_text()
    assert all(t.config["sim"]["truth"]["backlash_mm"] == 0.8 for t in changed.trials)
    with pytest.raises(SweepError, match=r"run with --set sim\.truth\.backlash_mm=0\.8"):
        run_sweep(load_sweep(f), out, backend=Backend.SERIAL, fn=counting_trial)
    f.write_text(f'paths = ["{tiny_csv}"]\nseeds = [5, 6]\n')  # the file edited: other trials
    second = run_sweep(
        load_sweep(f, ["sim.truth.backlash_mm=0.8"]), out, backend=Backend.SERIAL, fn=counting_trial
    )
    assert len(second.ran) == 2 and second.others == 2
    code, text = cli("--config", str(f), "--out", str(out), "--set", "sim.truth.backlash_mm=0.8")
    assert code == 0 and "other trials in --out" in text and "backlash_mm=0.8" in text


def interrupting_trial(spec):
    """run_trial, then a SIGINT as if typed at the terminal."""
    record = run_trial(spec)
    os.kill(os.getpid(), signal.SIGINT)
    return record


def test_sigint_stops_the_sweep_and_keeps_finished_trials(tmp_path, tiny_csv):
    """A SIGINT ends the sweep after the running trial; the rest run on the next call."""
    f = write(tmp_path, f'paths = ["{tiny_csv}"]\nseeds = [0, 1, 2]\n')
    sweep = load_sweep(f)
    out = tmp_path / "out"
    stopped = run_sweep(sweep, out, backend=Backend.SERIAL, fn=interrupting_trial, report=False)
    assert stopped.interrupted == "SIGINT"
    assert stopped.ran == [sweep.trials[0].trial_id]
    assert stopped.not_run == [t.trial_id for t in sweep.trials[1:]]
    assert len(list((out / "trials").glob("*.json"))) == 1
    EXECUTED.clear()
    rest = run_sweep(sweep, out, backend=Backend.SERIAL, fn=counting_trial, report=False)
    assert rest.interrupted is None and stopped.not_run == EXECUTED
    assert len(rest.records) == 3


def test_the_process_backend_gives_the_serial_records(tmp_path, three):
    """Two worker processes (spawn) produce the same records as the serial run, timings aside."""
    sweep = three["sweep"]
    outcome = run_sweep(sweep, tmp_path / "out", backend=Backend.PROCESS, workers=2, report=False)
    serial = [
        json.loads((three["out"] / "trials" / f"{t.trial_id}.json").read_text())
        for t in sweep.trials
    ]
    assert [comparable(r) for r in outcome.records] == [comparable(r) for r in serial]
    assert len({r["worker"] for r in outcome.records}) >= 1
    assert all(r["worker"] != serial[0]["worker"] for r in outcome.records)


def dying_trial(spec):
    """run_trial, but seed 1's worker is killed as the out-of-memory killer would (SIGKILL).

    The killed worker's process id goes to the file ``$DYING_PID_FILE`` names, where set.
    """
    if spec.seed == 1:
        where = os.environ.get("DYING_PID_FILE")
        if where:
            Path(where).write_text(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)
    return run_trial(spec)


def test_a_killed_worker_fails_only_its_own_trial_and_the_sweep_ends(
    tmp_path, tiny_csv, monkeypatch
):
    """A worker killed mid-trial failed every queued trial, then the driver hung for ever.

    The others (running in the other worker, or queued) run in a new pool; the trial whose
    worker died is failed, naming the signal and the worker (its record named the driver).
    """
    pid_file = tmp_path / "killed.pid"
    monkeypatch.setenv("DYING_PID_FILE", str(pid_file))
    f = write(tmp_path, f'paths = ["{tiny_csv}"]\nseeds = [0, 1, 2, 3]\n')
    sweep = load_sweep(f)
    faulthandler.dump_traceback_later(300, exit=True)  # a hang ends the suite, with a traceback
    try:
        outcome = run_sweep(
            sweep,
            tmp_path / "out",
            backend=Backend.PROCESS,
            workers=2,
            fn=dying_trial,
            report=False,
        )
    finally:
        faulthandler.cancel_dump_traceback_later()
    by_seed = {r["seed"]: r for r in outcome.records}
    assert sorted(by_seed) == [0, 1, 2, 3] and not outcome.not_run
    others = [by_seed[s]["status"] for s in (0, 2, 3)]
    assert all(status != "failed" for status in others), others
    assert by_seed[1]["status"] == "failed"
    assert "the worker process running this trial died (killed by SIGKILL" in by_seed[1]["error"]
    assert by_seed[1]["worker"] == f"{platform.node()}:{pid_file.read_text()}"


@pytest.mark.parametrize("start", ["lean head", "ray.init"])
def test_a_ray_sweep_on_a_local_two_cpu_ray(tmp_path, three, start, monkeypatch):
    """A local Ray (2 CPUs, started and stopped by tandem) runs the trials like the serial run.

    Both ways of starting it: tandem's lean head, and ``ray.init`` (where this Ray's node class
    does not fit the lean head's).
    """
    ray = pytest.importorskip("ray", reason="ray is not installed (pip install 'ray>=2.11,<3')")
    if start == "ray.init":
        monkeypatch.setattr(backends, "_lean_head", lambda num_cpus: None)
    sweep = three["sweep"]
    try:
        outcome = run_sweep(sweep, tmp_path / "out", backend=Backend.RAY, workers=2, report=False)
    except BackendUnavailableError as exc:
        pytest.skip(f"Ray cannot start here: {exc}")
    assert not ray.is_initialized()  # tandem started it, tandem stopped it
    serial = [
        json.loads((three["out"] / "trials" / f"{t.trial_id}.json").read_text())
        for t in sweep.trials
    ]
    assert [comparable(r) for r in outcome.records] == [comparable(r) for r in serial]


_SIGTERM_AFTER_THE_FIRST_RECORD = """
import os, signal, sys
from tandem.sweep import Backend, BackendUnavailableError, load_sweep, run_sweep

sweep = load_sweep(sys.argv[1])
try:
    out = run_sweep(
        sweep, sys.argv[2], backend=Backend.RAY, workers=2, report=False,
        on_record=lambda record: os.kill(os.getpid(), signal.SIGTERM),
    )
except BackendUnavailableError as exc:
    print("unavailable:", exc)
else:
    print("interrupted:", out.interrupted, len(out.ran), len(out.not_run))
"""


def test_sigterm_stops_a_ray_sweep_cleanly(tmp_path):
    """ray.init put its own SIGTERM handler in the driver, which killed it mid-sweep."""
    pytest.importorskip("ray", reason="ray is not installed (pip install 'ray>=2.11,<3')")
    path = tmp_path / "short.csv"  # 20 waypoints: trials long enough to be running at the signal
    save_path_csv(path, paper_path("paper2", default_cdm())[:20])
    seeds = ", ".join(str(seed) for seed in range(32))  # (trials not started cost nothing)
    f = write(tmp_path, f'paths = ["{path}"]\nseeds = [{seeds}]\n')
    done = subprocess.run(
        [sys.executable, "-c", _SIGTERM_AFTER_THE_FIRST_RECORD, str(f), str(tmp_path / "out")],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    if done.stdout.startswith("unavailable:"):
        pytest.skip(f"Ray cannot start here: {done.stdout}")
    assert done.returncode == 0, done.stderr[-2000:]
    name, ran, not_run = done.stdout.split()[-3:]
    assert name == "SIGTERM" and int(ran) >= 1 and int(not_run) >= 1, done.stdout
    assert len(list((tmp_path / "out" / "trials").glob("*.json"))) == int(ran)


def _ray_processes() -> dict[int, str]:
    """The descendants of this process that Ray started: pid -> command line."""
    import psutil

    found = {}
    for child in psutil.Process().children(recursive=True):
        try:
            found[child.pid] = " ".join(child.cmdline())
        except psutil.NoSuchProcess:
            continue
    return {pid: line for pid, line in found.items() if "ray" in line}


def test_the_local_ray_starts_only_what_a_sweep_uses_and_stops_all_of_it(monkeypatch):
    """A local Ray starts no autoscaler monitor, log monitor or dashboard server, and stops it all.

    Each of the three took about 0.7 CPU-s on the cores the trials share, and ``ray.shutdown``
    waited 1 s for the monitor.
    """
    import psutil

    from tandem.runtime import signals

    ray = pytest.importorskip("ray", reason="ray is not installed (pip install 'ray>=2.11,<3')")
    if ray.is_initialized():
        pytest.skip("another test left a Ray connected in this process")
    heads: list[object] = []
    lean_head = backends._lean_head
    monkeypatch.setattr(backends, "_lean_head", lambda n: heads.append(lean_head(n)) or heads[-1])
    before = _ray_processes()
    with signals.catching():  # as a sweep does: Ray's signal handlers do not outlive it
        try:
            stop = backends._start_ray(ray, 2, None)
        except BackendUnavailableError as exc:
            pytest.skip(f"Ray cannot start here: {exc}")
        assert stop is not None  # tandem started it: tandem stops it
        try:
            assert ray.cluster_resources().get("CPU") == 2
            worker = ray.get(ray.remote(num_cpus=1)(lambda: os.getpid()).remote())
            started = {pid: line for pid, line in _ray_processes().items() if pid not in before}
        finally:
            stop()
    assert not ray.is_initialized()
    if heads == [None]:
        pytest.skip(f"Ray {ray.__version__}'s node class does not fit the lean head: ray.init ran")
    lines = " ".join(started.values())
    assert "gcs_server" in lines and "raylet" in lines, lines
    for left_out in ("autoscaler/_private/monitor.py", "log_monitor.py", "dashboard/dashboard.py"):
        assert left_out not in lines, left_out
    assert worker in started  # the task ran in a worker of this head
    processes = []
    for pid in started:
        try:
            processes.append(psutil.Process(pid))
        except psutil.NoSuchProcess:
            continue
    _, alive = psutil.wait_procs(processes, timeout=10)  # (a stopped one may still be reaped)
    assert not alive, {p.pid: started[p.pid] for p in alive}


def test_the_lean_heads_workers_start_with_it():
    """Its workers started once the driver had connected: 0.35 s later to the first tasks."""
    pytest.importorskip("ray", reason="ray is not installed (pip install 'ray>=2.11,<3')")
    try:
        head = backends._lean_head(2)
    except Exception as exc:
        pytest.skip(f"Ray cannot start here: {exc}")
    if head is None:
        pytest.skip("this Ray's node class does not fit the lean head")
    workers = 0
    try:
        deadline = time.monotonic() + 20
        while workers < 2 and time.monotonic() < deadline:
            lines = _ray_processes().values()
            workers = sum(line.startswith("ray::IDLE") for line in lines)
            time.sleep(0.2)
    finally:
        head.kill_all_processes(check_alive=False, allow_graceful=True, wait=True)
    assert workers >= 2  # with no driver connected (Ray prestarts one a CPU)
    assert "RAY_enable_worker_prestart" not in os.environ  # (set while the head started)


def test_a_lean_head_that_fails_half_way_stops_what_it_started_and_ray_init_runs(
    tmp_path, three, monkeypatch
):
    """A head that failed after its GCS started left the GCS running, and the sweep failed."""
    ray = pytest.importorskip("ray", reason="ray is not installed (pip install 'ray>=2.11,<3')")
    from ray._private.node import Node

    if ray.is_initialized():
        pytest.skip("another test left a Ray connected in this process")
    real = Node.start_ray_processes
    calls = []

    def failing_once(self):
        calls.append(self)
        if len(calls) == 1:
            raise RuntimeError("the raylet did not start (made up by the test)")
        return real(self)

    monkeypatch.setattr(Node, "start_ray_processes", failing_once)
    before = _ray_processes()
    try:
        with pytest.warns(RuntimeWarning, match=r"lean local Ray did not start .*made up by the"):
            outcome = run_sweep(
                three["sweep"], tmp_path / "out", backend=Backend.RAY, workers=2, report=False
            )
    except BackendUnavailableError as exc:
        pytest.skip(f"Ray cannot start here: {exc}")
    assert len(calls) == 2  # the lean head's, then ray.init's
    assert [r["status"] for r in outcome.records] == ["completed", "completed", "failed"]
    assert not ray.is_initialized()
    import psutil

    left = [psutil.Process(pid) for pid in set(_ray_processes()) - set(before)]
    _, alive = psutil.wait_procs(left, timeout=10)
    assert not alive, [p.cmdline() for p in alive]


def test_closing_the_ray_records_before_the_first_one_stops_ray(three):
    """Ray started with execute() and stayed up when its records were closed unread."""
    ray = pytest.importorskip("ray", reason="ray is not installed (pip install 'ray>=2.11,<3')")
    if ray.is_initialized():
        pytest.skip("another test left a Ray connected in this process")
    try:
        records = backends.execute(three["sweep"].trials, backend=Backend.RAY, workers=2)
    except BackendUnavailableError as exc:
        pytest.skip(f"Ray cannot start here: {exc}")
    assert ray.is_initialized()
    records.close()
    assert not ray.is_initialized()


@pytest.mark.parametrize("waypoints", [0, 7])
def test_the_sweep_benchmark_runs_whole_or_shortened_paper2_trials(tmp_path, waypoints):
    from tandem.sim.paths import load_path_csv
    from tandem.sweep.bench import _sweep

    whole = paper_path("paper2", default_cdm())
    sweep, n = _sweep(tmp_path, 3, waypoints)
    assert n == (waypoints or len(whole))
    assert [t.seed for t in sweep.trials] == [0, 1, 2]
    points = load_path_csv(tmp_path / "bench-path.csv")
    assert points.shape == (n, 3)
    assert points == pytest.approx(whole[:n], abs=1e-7)  # the file holds tenths of a µm


def test_tables_that_set_other_keys_than_the_swept_ones_are_accepted(tmp_path, tiny_csv):
    """A table beside a key inside it is refused only where both set the same key.

    Comparing key prefixes refused run = [{time_limit_s}], and sim.truth = [{twist_deg}] beside
    sim.truth.backlash_mm, which set nothing twice (nor run.seed or run.path).
    """
    f = write(
        tmp_path,
        f'paths = ["{tiny_csv}"]\n[parameters]\n"sim.truth.backlash_mm" = [0.1, 0.2]\n'
        '"sim.truth" = [{twist_deg = 0.0}, {twist_deg = 1.0}]\n'
        '"run" = [{time_limit_s = 30.0}]\n',
    )
    sweep = load_sweep(f, ["run={rate_hz=125.0}", "sim={tracker={noise_rms_mm=0.3}}"])
    assert len(sweep.trials) == 4
    assert {t.config["sim"]["truth"]["twist_deg"] for t in sweep.trials} == {0.0, 1.0}


def test_a_set_table_holding_a_swept_key_is_refused(tmp_path, tiny_csv):
    """--set sim.truth={...} was silently replaced by the swept sim.truth.backlash_mm."""
    f = write(tmp_path, f'paths = ["{tiny_csv}"]\n[parameters]\n"sim.truth.backlash_mm" = [0.1]\n')
    with pytest.raises(SweepError, match=r"sim\.truth\.backlash_mm is swept.*set it in one place"):
        load_sweep(f, ["sim.truth={backlash_mm=0.2}"])


def test_without_seeds_the_trials_take_the_base_configurations_seed(tmp_path, tiny_csv):
    """The base's path was used, its run.seed dropped for 0."""
    base = write(tmp_path, f'[run]\nseed = 5\npath = "{tiny_csv}"\n', "base.toml")
    (trial,) = load_sweep(write(tmp_path, f'base = "{base}"\n', "s.toml")).trials
    assert trial.seed == 5
    (listed,) = load_sweep(write(tmp_path, f'base = "{base}"\nseeds = [2]\n', "t.toml")).trials
    assert listed.seed == 2


def test_a_huge_random_design_is_refused_before_anything_is_drawn(tmp_path, tiny_csv):
    """A random design of 1e8 samples drew for minutes, took 18 GB and ignored Ctrl-C."""
    f = write(
        tmp_path,
        f'paths = ["{tiny_csv}"]\ndesign = "random"\nsamples = 100000000\n'
        '[parameters]\n"controller.kp" = {low = 0.1, high = 1.0}\n',
    )
    started = time.monotonic()
    with pytest.raises(SweepError, match=r"100000000 trials .* is more than 100000"):
        load_sweep(f)
    assert time.monotonic() - started < 10


def test_a_backend_that_cannot_start_leaves_no_out_behind(tmp_path, tiny_csv, monkeypatch):
    """A Ray that cannot start (or connect) left --out/trials/ behind, empty."""
    import tandem.sweep.campaign as campaign

    def cannot(*args, **kwargs):
        raise BackendUnavailableError("cannot start a local Ray: it is not there")

    monkeypatch.setattr(campaign, "execute", cannot)
    sweep = load_sweep(write(tmp_path, f'paths = ["{tiny_csv}"]\n'))
    with pytest.raises(BackendUnavailableError):
        run_sweep(sweep, tmp_path / "out", backend=Backend.SERIAL, report=False)
    assert not (tmp_path / "out").exists()


def test_the_sweep_benchmark_times_the_serial_trials_before_and_after_the_parallel_ones(
    capsys, monkeypatch
):
    """A VM's speed drifted 1.6x within minutes: the share comes from both ends, drift named."""
    from tandem.sweep import bench as bench_module
    from tandem.sweep.bench import _print, bench

    order = []
    timed = bench_module._timed

    def recorded(sweep, out, backend, **kw):
        order.append((backend.value, len(sweep.trials)))
        return timed(sweep, out, backend, **kw)

    monkeypatch.setattr(bench_module, "_timed", recorded)
    result = bench(trials=3, waypoints=7, workers=2, ray=False, start_methods=("fork",))
    assert order == [("serial", 1), ("process", 3), ("serial", 2)]
    s = result["serial"]
    # 3 trials: one before the pool's run, two after it.
    assert s["trial_sum_s"] == pytest.approx(s["mean_before_s"] + 2 * s["mean_after_s"])
    assert s["drift"] == pytest.approx(s["mean_after_s"] / s["mean_before_s"])
    assert result["core_share_s"] == pytest.approx(s["trial_sum_s"] / 2)
    (fork,) = result["runs"].values()
    assert fork["ratio"] == pytest.approx(fork["wall_s"] / result["core_share_s"])
    assert fork["contention"] == pytest.approx(fork["trial_sum_s"] / s["trial_sum_s"])
    _print(result)
    out = " ".join(capsys.readouterr().out.split())
    assert f"{s['mean_before_s']:.2f} s on average before the parallel runs" in out
    assert ("the host's speed changed by" in out) == (abs(s["drift"] - 1) > 0.10)


def test_the_sweep_benchmark_refuses_a_negative_waypoint_count(capsys):
    from tandem.sweep.bench import main as bench_main

    with pytest.raises(SystemExit) as exc:
        bench_main(["--waypoints", "-1"])
    assert exc.value.code == 2
    assert "--waypoints must be 0 (the whole path) or 2..66" in capsys.readouterr().err


def test_the_sweep_benchmarks_waypoint_count_is_paper2s(tmp_path):
    """--waypoints 100 timed 66 waypoints without a word; the count is the path's."""
    from tandem.sweep.bench import PAPER2_WAYPOINTS

    assert len(paper_path("paper2", default_cdm())) == PAPER2_WAYPOINTS


@pytest.mark.parametrize("item", ["run.seed=9", "run.path='paper1'", 'run={seed=9, path="p"}'])
def test_set_of_a_key_the_sweep_file_sets_for_every_trial_is_refused(tmp_path, tiny_csv, item):
    """--set run.seed (or run.path beside a paths list) was silently overridden by the file."""
    f = write(tmp_path, f'paths = ["{tiny_csv}"]\nseeds = [0, 1]\n')
    with pytest.raises(SweepError, match="set it there"):
        load_sweep(f, [item])
    if item.startswith("run.path"):  # without a paths list, the trials take the base's path
        (trial,) = load_sweep(write(tmp_path, "seeds = [0]\n", "no_paths.toml"), [item]).trials
        assert trial.path == "paper1"


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (
            ["--backend", "serial", "--workers", "4"],
            "--workers 4 has no effect with --backend serial",
        ),
        (
            ["--set", "igtl.port=1234"],
            "--set igtl.port=1234: it would have no effect: sweeps do not",
        ),
        (
            ["--set", "teleop.max_speed_mm_s=3"],
            "--set teleop.max_speed_mm_s=3: it would have no effect: sweeps run path-following",
        ),
    ],
)
def test_sweep_options_without_effect_are_refused(tmp_path, tiny_csv, capsys, extra, message):
    f = write(tmp_path, f'paths = ["{tiny_csv}"]\nseeds = [0]\n')
    out = tmp_path / "out"
    code, printed = cli("--config", str(f), "--out", str(out), *extra)
    assert code == 2
    assert message in " ".join(capsys.readouterr().err.split())
    assert printed == "" and not out.exists()


@pytest.mark.parametrize(
    ("parameters", "idle"),
    [
        ('"controller.tracker_noise_mm" = [0.2, 0.5]', "controller.tracker_noise_mm"),
        ('"controller.max_play_mm" = {low = 0.5, high = 2.0}', "controller.max_play_mm"),
        (
            '"controller.jacobian" = ["adaptive"]\n"controller.kd" = [0.1, 0.3]',
            "controller.kd",
        ),
    ],
)
def test_a_swept_key_without_effect_in_any_trial_is_refused(tmp_path, tiny_csv, parameters, idle):
    """Sweeping the adaptive filter's noise with the static Jacobian ran identical trials.

    They had different ids, so neither the grid's duplicate check nor a resume caught them.
    """
    design = 'design = "random"\nsamples = 3\n' if "low" in parameters else ""
    head = f'paths = ["{tiny_csv}"]\nseeds = [0]\n{design}[parameters]\n'
    f = write(tmp_path, f"{head}{parameters}\n")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NoEffectWarning)  # (the key's own, where there is one)
        with pytest.raises(SweepError, match=rf"{re.escape(idle)} has no effect in these trials"):
            load_sweep(f)
        # Where it has an effect at some points (the adaptive Jacobian's), the sweep is planned;
        # its static trials are one trial, run once (their values change nothing there).
        if "max_play" in parameters or "noise" in parameters:
            f.write_text(f.read_text() + '"controller.jacobian" = ["static", "adaptive"]\n')
            sweep = load_sweep(f)
            jacobians = [t.parameters["controller.jacobian"] for t in sweep.trials]
            static = jacobians.count("static")
            assert static == 1 if "noise" in parameters else static <= 1  # (random: as drawn)
            assert len(sweep.trials) + sweep.duplicates == (4 if "noise" in parameters else 3)


@pytest.mark.parametrize("backlash", [16, 40])  # 32 and 80 settings of the other keys
def test_a_key_with_an_effect_after_a_grids_first_points_is_not_refused(
    tmp_path, tiny_csv, backlash
):
    """The Jacobian listed first, static first: its first 32 points were all static.

    The adaptive filter's noise was tried there alone and refused as without effect, though
    the adaptive half of the grid reads it.
    """
    values = ", ".join(f"{0.05 * i:.2f}" for i in range(backlash))
    f = write(
        tmp_path,
        f'paths = ["{tiny_csv}"]\nseeds = [0]\n[parameters]\n'
        '"controller.jacobian" = ["static", "adaptive"]\n'
        '"controller.tracker_noise_mm" = [0.2, 0.5]\n'
        f'"sim.truth.backlash_mm" = [{values}]\n',
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NoEffectWarning)
        sweep = load_sweep(f)
    # Each static trial once (the noise changes nothing there), each adaptive one per noise.
    assert len(sweep.trials) == 3 * backlash and sweep.duplicates == backlash


def test_a_random_designs_bound_beside_anothers_draw_is_no_trial(tmp_path, tiny_csv):
    """A bound the design never drew beside another key's draw may be refused as settings.

    cable_max_mm's low bound (1.5 mm) beside the drawn cable_min_mm (above 1.5 mm at both
    points) was no configuration at all: the key was refused as without effect (or, before,
    the sweep as a bad configuration), though the two points differ in it.
    """
    f = write(
        tmp_path,
        f'paths = ["{tiny_csv}"]\nseeds = [0]\ndesign = "random"\nsamples = 2\n'
        "random_seed = 1\n[parameters]\n"
        '"fixtures.cable_min_mm" = {low = 0.01, high = 2.0}\n'
        '"fixtures.cable_max_mm" = {low = 1.5, high = 5.0}\n',
    )
    trials = load_sweep(f).trials
    assert len(trials) == 2
    assert all(t.parameters["fixtures.cable_min_mm"] > 1.5 for t in trials)  # as described


def test_a_key_checked_on_its_own_warns_only_where_a_trial_has_no_use_for_it(tmp_path, tiny_csv):
    """A swept key warns of having no effect only where a trial runs without its use.

    controller.max_play_mm with only the adaptive Jacobian swept warned "no effect with the
    static Jacobian": each value's own check was taken for a trial. A static trial still warns.
    """
    params = '"controller.max_play_mm" = [0.8, 1.4]\n"controller.jacobian" = ["adaptive"]\n'
    f = write(tmp_path, f'paths = ["{tiny_csv}"]\nseeds = [0]\n[parameters]\n{params}')
    with warnings.catch_warnings():
        warnings.simplefilter("error", NoEffectWarning)
        assert len(load_sweep(f).trials) == 2
    f.write_text(f.read_text().replace('["adaptive"]', '["adaptive", "static"]'))
    with pytest.warns(
        NoEffectWarning, match=r"max_play_mm = [0-9.]+ has no effect with the static"
    ):
        assert len(load_sweep(f).trials) == 3  # the static trials are one


def test_a_bases_streaming_and_teleoperation_settings_are_warned_about(tmp_path, tiny_csv):
    """A base's [igtl] and [teleop] were dropped without a word (experiment warns of them)."""
    from tandem.config.loading import UnreadSettingWarning

    base = write(tmp_path, "[igtl]\nport = 18000\n", "base.toml")
    f = write(tmp_path, f'base = "{base}"\npaths = ["{tiny_csv}"]\nseeds = [0]\n')
    with pytest.warns(UnreadSettingWarning, match=r"igtl\.port = 18000 has no effect in tandem sw"):
        assert len(load_sweep(f).trials) == 1


def test_a_teleop_parameter_cannot_be_swept(tmp_path, tiny_csv):
    f = write(
        tmp_path,
        f'paths = ["{tiny_csv}"]\nseeds = [0]\n[parameters]\n"teleop.max_speed_mm_s" = [1, 2]\n',
    )
    with pytest.raises(SweepError, match=r"parameters\.teleop\.max_speed_mm_s cannot be swept"):
        load_sweep(f)


def test_a_table_swept_whole_keeps_the_summary_key_of_its_name():
    """Sweeping "controller" = [{kp = 0.5}, ...] overwrote the summary's controller (the mode)."""
    from tandem.sweep.results import flatten_record

    record = {
        "trial_id": "t1",
        "path": "paper1",
        "seed": 0,
        "parameters": {"controller": {"kp": 0.5, "kd": 0.1}},
        "status": "completed",
        "summary": {"controller": "paper", "mean_error_mm": 0.3, "statuses": {"solved": 9}},
    }
    row = flatten_record(record, ["controller"])
    assert row["controller"] == '{"kp": 0.5, "kd": 0.1}'
    assert row["result.controller"] == "paper"
    assert row["mean_error_mm"] == 0.3 and row["statuses.solved"] == 9
    assert "result.mean_error_mm" not in row


def test_a_summary_table_null_in_some_trials_is_no_column_of_its_own():
    """A static trial's "adaptive": null beside the adaptive ones' keys was an all-null column."""
    from tandem.sweep.results import table_columns

    def record(tid, adaptive):
        summary = {"mean_error_mm": 0.3, "adaptive": adaptive}
        return {"trial_id": tid, "path": "p", "seed": 0, "parameters": {}, "summary": summary}

    columns, _ = table_columns([record("a", None), record("b", {"filter_updates": 433})], [])
    assert "adaptive" not in columns and columns["adaptive.filter_updates"] == [None, 433]
    columns, _ = table_columns([record("a", None)], [])
    assert columns["adaptive"] == [None]  # no trial has its keys: the column says it is null


def test_a_second_sweep_into_a_running_sweeps_out_is_refused(tmp_path, tiny_csv):
    """Both passed the manifest's check (written at the end); the last replaced the table."""
    from tandem.sweep.results import ResultStore

    f = write(tmp_path, f'paths = ["{tiny_csv}"]\n')
    sweep = load_sweep(f)
    out = tmp_path / "out"
    store = ResultStore.open(out, sweep.source, [t.trial_id for t in sweep.trials])
    with store.lock(), pytest.raises(SweepError, match="another tandem sweep is running there"):
        run_sweep(sweep, out, backend=Backend.SERIAL, report=False)
    outcome = run_sweep(sweep, out, backend=Backend.SERIAL, report=False)  # free again: runs
    assert len(outcome.records) == 1 and not (out / "trials" / ".lock").exists()


def test_an_empty_table_keeps_the_fixed_columns_types(tmp_path):
    """A sweep stopped before any trial wrote a table whose seed and times were strings."""
    pa = pytest.importorskip("pyarrow", reason="pyarrow is not installed")
    import pyarrow.parquet as pq

    from tandem.sweep.results import TABLE_FILE, write_tables

    write_tables([], ["controller.kp"], tmp_path)
    schema = pq.read_schema(tmp_path / TABLE_FILE)
    assert schema.field("seed").type == pa.int64()
    assert schema.field("trial_wall_s").type == pa.float64()
    assert schema.field("trial_id").type == pa.string()
    # A swept key's column takes its planned values' type (it was text before any trial ended).
    planned = [{"controller.kp": 0.5, "fixtures.rcm_planes": 8, "controller.jacobian": "static"}]
    write_tables([], list(planned[0]), tmp_path, planned)
    schema = pq.read_schema(tmp_path / TABLE_FILE)
    assert schema.field("controller.kp").type == pa.float64()
    assert schema.field("fixtures.rcm_planes").type == pa.int64()
    assert schema.field("controller.jacobian").type == pa.string()


def test_a_set_item_without_effect_in_any_trial_is_refused(tmp_path, tiny_csv):
    """``--set controller.tracker_noise_mm`` with the static Jacobian only changed the ids.

    Accepted, it ran every trial again, the same trials; a swept key like it was refused. Where
    some trial uses it (an adaptive one), or it sets the value the base has, it is accepted.
    """
    static = write(tmp_path, f'paths = ["{tiny_csv}"]\nseeds = [0, 1]\n', "static.toml")
    with pytest.raises(SweepError, match=r"--set controller\.tracker_noise_mm=0\.5 has no effect"):
        load_sweep(static, ["controller.tracker_noise_mm=0.5"])
    path_tracking = [
        "controller.tracker_noise_mm=0.35",
        "controller.kd=0.3",
        "controller.tracking=path",
    ]
    with warnings.catch_warnings():  # (the base warns of kd with path tracking, as a run does)
        warnings.simplefilter("ignore", NoEffectWarning)
        with pytest.raises(SweepError, match=r"--set controller\.kd=0\.3 has no effect"):
            load_sweep(static, path_tracking)
    same = load_sweep(static, ["controller.tracker_noise_mm=0.35"])  # the default: no change
    assert [t.trial_id for t in same.trials] == [t.trial_id for t in load_sweep(static).trials]
    both = write(
        tmp_path,
        f'paths = ["{tiny_csv}"]\n[parameters]\n"controller.jacobian" = ["static", "adaptive"]\n',
        "both.toml",
    )
    assert len(load_sweep(both, ["controller.tracker_noise_mm=0.5"]).trials) == 2
    assert len(load_sweep(static, ["controller.kp=0.5"]).trials) == 2


def test_a_set_item_is_tried_beside_every_value_of_the_swept_keys(tmp_path, tiny_csv):
    """Only a grid's first 32 points were tried: all static there, the noise was refused."""
    noise = ", ".join(f"{0.1 + 0.05 * i:.2f}" for i in range(6))
    backlash = ", ".join(f"{0.1 * i:.1f}" for i in range(6))
    f = write(
        tmp_path,
        f'paths = ["{tiny_csv}"]\n[parameters]\n"controller.jacobian" = ["static", "adaptive"]\n'
        f'"sim.truth.backlash_mm" = [{backlash}]\n"sim.tracker.noise_rms_mm" = [{noise}]\n',
    )
    sweep = load_sweep(f, ["controller.tracker_noise_mm=0.5"])
    assert len(sweep.trials) == 72


def test_a_set_item_the_others_need_is_not_judged_without_it(tmp_path, tiny_csv):
    """Tried without one --set item, the other's base was refused, and so was the sweep."""
    f = write(tmp_path, f'paths = ["{tiny_csv}"]\nseeds = [0]\n')
    items = ["supervisor.tracker_max_age_s=0.5", "sim.tracker.latency_ms=300"]
    assert len(load_sweep(f, items).trials) == 1


def test_two_path_files_with_the_same_waypoints_are_refused_saying_so(tmp_path, tiny_csv):
    """A copy of a path file under another name is the same trials (their ids are its content).

    A grid was refused as a point written twice (the message named the same point twice); a
    random design dropped the copy's trials as repeated draws.
    """
    copy = tmp_path / "copy.csv"
    copy.write_bytes(tiny_csv.read_bytes())
    for design in ("", 'design = "random"\nsamples = 2\n'):
        f = write(
            tmp_path,
            f'paths = ["{tiny_csv}", "{copy}"]\n{design}[parameters]\n"controller.kp" = [0.5, 0.6]\n',
        )
        with pytest.raises(SweepError, match=r"holds the same waypoints as .*tiny\.csv"):
            load_sweep(f)


def test_a_built_in_paths_name_that_is_also_a_file_beside_the_sweep_warns(tmp_path, tiny_csv):
    """A sweep listing paper2 beside a file named paper2 ran the built-in, without a word."""
    from tandem.sim.campaign import PathNameWarning

    (tmp_path / "paper2").write_bytes(tiny_csv.read_bytes())
    f = write(tmp_path, 'paths = ["paper2"]\nseeds = [0]\n')
    with pytest.warns(PathNameWarning, match=r"paper2 is a built-in path, which runs"):
        assert load_sweep(f).trials[0].path == "paper2"
    f.write_text('paths = ["./paper2"]\nseeds = [0]\n')
    assert load_sweep(f).trials[0].config["run"]["path"].endswith("paper2")


SET = "faults.arm_error_at_s=1000"


@pytest.mark.parametrize("backend", ["serial", "process"])
def test_a_trials_warnings_are_in_its_record_and_said_once_by_the_driver(
    tmp_path, tiny_csv, capfd, backend
):
    """A worker's warnings printed themselves as Python's file:line across the progress bar.

    Each kind is said once (a fault's warning names each trial's end: one line a trial before).
    """
    from tandem.sim.faults import FaultNotReachedWarning

    f = write(tmp_path, f'paths = ["{tiny_csv}"]\nseeds = [0, 1, 2]\n')
    out = tmp_path / "out"
    argv = ["--config", str(f), "--out", str(out), "--backend", backend]
    with warnings.catch_warnings():  # (the suite makes warnings errors; a worker has its own)
        warnings.simplefilter("always", FaultNotReachedWarning)
        code, _ = cli(*argv, *(["--workers", "2"] if backend == "process" else []), "--set", SET)
    assert code == 0
    err = " ".join(capfd.readouterr().err.split())
    records = [json.loads(p.read_text()) for p in (out / "trials").glob("*.json")]
    said = [m for r in records for m in r["warnings"]]
    assert len(said) == 3 and all(
        "faults.arm_error_at_s = 1000 s: the run ended" in m for m in said
    )
    assert err.count("warning: trial ") == 1 and "later trials' warnings like it" in err
    assert "FaultNotReachedWarning" not in err and ".py:" not in err  # nothing printed raw


def test_a_trial_that_does_not_read_a_swept_key_is_left_out_of_its_plots(tmp_path, tiny_csv):
    """The static trial, run once for both tracker noises, stood in the 0.2 box (a review).

    That box then held the static Jacobian's errors beside an adaptive one's, and the plot showed
    the tracker noise 0.2 seven times worse than 0.5.
    """
    f = write(
        tmp_path,
        f'paths = ["{tiny_csv}"]\n[parameters]\n"controller.jacobian" = ["static", "adaptive"]\n'
        '"controller.tracker_noise_mm" = [0.2, 0.5]\n',
    )
    sweep = load_sweep(f)
    unread = {
        (t.parameters["controller.jacobian"], t.parameters[NOISE]): t.unread for t in sweep.trials
    }
    assert unread == {("static", 0.2): (NOISE,), ("adaptive", 0.2): (), ("adaptive", 0.5): ()}
    outcome = run_sweep(sweep, tmp_path / "out", backend=Backend.SERIAL)
    static = next(r for r in outcome.records if r["parameters"]["controller.jacobian"] == "static")
    assert static["unread_parameters"] == [NOISE]
    page = (tmp_path / "out" / REPORT_FILE).read_text()
    assert (
        f"1 trial whose settings do not read {NOISE} (it has no effect with them) is left out"
        in page
    )
    assert page.count("whose settings do not read") == 1  # the Jacobian's plot holds every trial
    # Judged by the keys a trial reads, not by value: the default first, auto tracking, a table.
    for params, key, expected in [
        (f'"controller.jacobian" = ["static", "adaptive"]\n"{NOISE}" = [0.35, 0.7]', NOISE, 1),
        ('"controller.tracking" = ["auto", "path", "waypoint"]', "controller.tracking", 0),
        ('"controller" = [{jacobian = "static"}, {jacobian = "adaptive"}]', "controller", 0),
    ]:
        f.write_text(f'paths = ["{tiny_csv}"]\n[parameters]\n{params}\n')
        flagged = [t for t in load_sweep(f).trials if key in t.unread]
        assert len(flagged) == expected, params


NOISE = "controller.tracker_noise_mm"


@pytest.mark.parametrize(
    "sets",
    [
        ["controller.jacobian='static'", "controller.tracker_noise_mm=0.35"],  # the default
        ["controller.jacobian='static'", "controller.tracking='path'", "controller.kd=0.2"],
        ["controller.jacobian='adaptive'", "controller.kd=0.2"],  # auto: path tracking
        ["calibration.source='truth'", "sim.calibration.pivot_poses=12"],
        ["controller.tracking='auto'"],
    ],
)
def test_the_unread_keys_are_those_the_effective_configuration_resets(sets):
    """A swept value equal to the default, auto tracking and tables were judged by value."""
    from tandem.config import load_config
    from tandem.sweep.design import _leaves, effective_config, unread_keys

    cfg = load_config(None, sets, check_unused=False)
    used = effective_config(cfg).model_dump(mode="json")
    default = load_config(None, []).model_dump(mode="json")
    unread = unread_keys(cfg)
    for key in unread:  # each at its default in the effective configuration
        section, *rest = key.split(".")
        value, base = used[section], default[section]
        for part in rest:
            value, base = value[part], base[part]
        assert value == base, key
    assert "controller.tracking" not in unread
    assert _leaves("controller", {"jacobian": "static", "kp": 0.5}) == {
        "controller.jacobian",
        "controller.kp",
    }


def test_the_page_of_a_stopped_sweep_counts_the_trials_not_run(tmp_path, tiny_csv):
    """Stopped early, its page began "1 trials: 1 completed" (or "0 trials: no trials")."""
    f = write(tmp_path, f'paths = ["{tiny_csv}"]\nseeds = [0, 1, 2]\n')
    run_sweep(load_sweep(f), tmp_path / "out", backend=Backend.SERIAL, fn=interrupting_trial)
    page = (tmp_path / "out" / REPORT_FILE).read_text()
    assert "<p>3 trials in the sweep, 1 finished (1 completed), 2 not run.</p>" in page


def test_report_on_a_sweep_folder_points_to_its_page(tmp_path, tiny_csv, capsys):
    """`tandem report DIR` on a sweep's --out said only "holds no tandem run directory"."""
    f = write(tmp_path, f'paths = ["{tiny_csv}"]\nseeds = [0]\n')
    out = tmp_path / "out"
    assert cli("--config", str(f), "--out", str(out), "--backend", "serial")[0] == 0
    capsys.readouterr()
    assert main(["report", str(out), "--out", str(tmp_path / "r.html")]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert (
        f"it is a sweep's folder, whose trials keep no run logs: its page is {out / REPORT_FILE}"
        in err
    )


def test_a_dry_run_on_a_started_out_says_which_trials_finished(tmp_path, tiny_csv):
    """--dry-run listed every trial, not which a run would skip (a review)."""
    f = write(tmp_path, f'paths = ["{tiny_csv}"]\nseeds = [0]\n')
    out = tmp_path / "out"
    assert cli("--config", str(f), "--out", str(out), "--backend", "serial")[0] == 0
    f.write_text(f'paths = ["{tiny_csv}"]\nseeds = [0, 1]\n')  # one more seed
    code, text = cli("--config", str(f), "--out", str(out), "--dry-run")
    assert code == 0
    flat = " ".join(text.split())
    assert f"1 of them finished earlier in {out}: a run now would run 1" in flat
    assert "completed" in text  # the finished trial's row


def test_a_run_configuration_given_as_a_sweep_file_and_back_says_which_it_is(tmp_path):
    """Each was "unknown key (known: ...)" once per table (a review)."""
    sim_toml = Path(__file__).resolve().parents[1] / "examples" / "sim.toml"
    with pytest.raises(SweepError, match=r"is a run configuration \(it has .*\[devices\]") as e:
        load_sweep(sim_toml)
    assert "base = " in str(e.value)
    from tandem.config import ConfigError, load_config

    small = sim_toml.parent / "sweep-small.toml"
    with pytest.raises(ConfigError, match=r"is a sweep file .* tandem sweep --config"):
        load_config(small)
