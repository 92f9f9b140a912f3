"""CDM kinematics: the paper's model, its derivative, tangent, range checks and the file format."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from conftest import numeric_jacobian
from tandem.errors import InvalidInputError
from tandem.kinematics import CDMForm, CDMModel, CDMParameters, default_cdm
from tandem.kinematics.cdm import bernstein_basis, fit_bernstein_weights


def paper_form_model() -> CDMModel:
    """A model in the paper's form (sines of p_x), with made-up but smooth coefficients."""
    return CDMModel(
        CDMParameters(
            x_coeffs=np.array([0.0, 0.004, 0.009, 0.013, 0.016, 0.019]),
            z_coeffs=np.zeros(0),
            sine=np.array([[0.035, 20.0, np.pi / 2], [0.001, 80.0, 0.3], [-0.0005, 150.0, 0.1]]),
            cable_norm_m=0.005,
            cable_min_m=0.0,
            cable_max_m=0.005,
            length_m=0.035,
            outer_diameter_m=0.006,
            form=CDMForm.PAPER,
        )
    )


MODELS = {"standin-bernstein": default_cdm, "paper-form": paper_form_model}


@pytest.mark.parametrize("name", MODELS)
def test_derivative_matches_finite_differences_over_the_whole_range(name):
    """dp/dl matches central differences everywhere in the valid range."""
    m = MODELS[name]()
    lo, hi = m.params.cable_min_m, m.params.cable_max_m
    h = 1e-7
    for l in np.linspace(lo + h, hi - h, 60):
        fd = (m.position(l + h) - m.position(l - h)) / (2 * h)
        assert m.derivative(l) == pytest.approx(fd, rel=1e-6, abs=1e-7)
        rate_fd = (m.bend_angle(l + h) - m.bend_angle(l - h)) / (2 * h)
        assert m.bend_rate(l) == pytest.approx(rate_fd, rel=1e-5, abs=1e-3)


@pytest.mark.parametrize("name", MODELS)
def test_tip_frame_jacobian_matches_finite_differences(name):
    """The tip frame's translation and rotation derivatives are [dp/dl; dθ/dl · y]."""
    m = MODELS[name]()
    for l in np.linspace(0.0005, m.params.cable_max_m - 0.0005, 12):
        J = numeric_jacobian(lambda x: m.tip_frame(float(x[0])), np.array([l]), h=1e-7)
        expected = np.concatenate([m.derivative(l), [0.0, m.bend_rate(l), 0.0]])
        assert J[:, 0] == pytest.approx(expected, rel=1e-5, abs=1e-6)


def test_straight_at_zero_cable():
    """With no cable pulled the tip is straight ahead: x = 0, z = length, tangent = z."""
    m = default_cdm()
    assert m.position(0.0) == pytest.approx([0.0, 0.0, 0.035], abs=1e-12)
    assert m.tangent(0.0) == pytest.approx([0.0, 0.0, 1.0], abs=1e-12)


def test_standin_bends_as_documented():
    """The stand-in bends ~90° at 5 mm and ~180° at 18 mm of cable, and keeps its length."""
    m = default_cdm()
    assert np.rad2deg(m.bend_angle(0.005)) == pytest.approx(90.0, abs=1.0)
    assert np.rad2deg(m.bend_angle(0.018)) == pytest.approx(180.0, abs=1.0)
    assert m.params.stand_in
    assert "STAND-IN" in m.params.description
    # The arc through the tip with the tangent estimate has the CDM's length.
    for l in (0.002, 0.005, 0.012):
        pts = m.shape(l, n=400)
        assert np.linalg.norm(np.diff(pts, axis=0), axis=1).sum() == pytest.approx(0.035, rel=0.01)
        assert pts[-1] == pytest.approx(m.position(l), abs=1e-12)


def test_tip_frame_is_a_rotation():
    """The tip frame's rotation is orthonormal and its z axis is the tangent."""
    m = default_cdm()
    for l in np.linspace(0, 0.018, 7):
        T = m.tip_frame(l)
        assert T[:3, :3].T @ T[:3, :3] == pytest.approx(np.eye(3), abs=1e-12)
        assert T[:3, 2] == pytest.approx(m.tangent(l))


@pytest.mark.parametrize("value", [-0.001, 0.0181, np.nan, np.inf, 5.0])
def test_outside_the_valid_range_fails_loudly(value):
    """Cable lengths outside 0-18 mm (or not finite) raise and name the allowed range."""
    with pytest.raises(InvalidInputError, match="valid range"):
        default_cdm().position(value)


def test_millimetres_are_caught_with_a_hint():
    """Passing 3 (mm) instead of 0.003 (m) says how to convert."""
    with pytest.raises(InvalidInputError, match="m_from_mm"):
        default_cdm().position(3.0)


def test_parameters_round_trip_through_json(tmp_path):
    """Saved parameters load back identical."""
    for factory in MODELS.values():
        p = factory().params
        path = tmp_path / "cdm.json"
        p.save(path)
        q = CDMParameters.load(path)
        assert q.form is p.form
        assert q.x_coeffs == pytest.approx(p.x_coeffs)
        assert q.z_coeffs.shape == p.z_coeffs.shape
        assert q.sine.shape == p.sine.shape
        assert CDMModel(q).position(0.003) == pytest.approx(CDMModel(p).position(0.003))
        assert q.straight_length_sd_m is None and "straight_length_sd_m" not in p.to_dict()
    fitted = dataclasses.replace(default_cdm().params, straight_length_sd_m=2.5e-5)
    fitted.save(path)
    assert CDMParameters.load(path).straight_length_sd_m == 2.5e-5


def test_malformed_parameter_files_are_rejected(tmp_path):
    """A wrong format tag, an unknown form or a missing key each give a clear error."""
    good = default_cdm().params.to_dict()
    for change, fragment in [
        ({"format": "other"}, "tandem-cdm-v1"),
        ({"form": "spline"}, "form"),
        ({"x_bernstein_m": [0.0]}, "x_coeffs"),
        ({"bend_plane_rad": float("inf")}, r"bend_plane_rad must be a finite angle .*got inf"),
        ({"bend_plane_rad": 7.0}, r"bend_plane_rad .*\[-2π, 2π\] rad; got 7\.0"),
        ({"straight_length_sd_m": -1e-5}, r"straight_length_sd_m .*\[0, length_m\) m; got -1e-05"),
        ({"straight_length_sd_m": float("nan")}, r"straight_length_sd_m must be a finite length"),
    ]:
        path = tmp_path / "bad.json"
        path.write_text(json.dumps({**good, **change}))
        with pytest.raises(InvalidInputError, match=fragment):
            CDMParameters.load(path)
    broken = dict(good)
    del broken["cable_max_m"]
    path = tmp_path / "missing.json"
    path.write_text(json.dumps(broken))
    with pytest.raises(InvalidInputError, match="cable_max_m"):
        CDMParameters.load(path)


def test_bernstein_fit_recovers_a_polynomial():
    """A degree-4 Bernstein polynomial is recovered exactly from its samples."""
    w = np.array([0.0, 0.002, -0.001, 0.004, 0.003])
    l = np.linspace(0.0, 0.01, 30)
    y = np.array([bernstein_basis(li / 0.01, 4) @ w for li in l])
    assert fit_bernstein_weights(l, y, degree=4, cable_norm_m=0.01) == pytest.approx(w, abs=1e-12)
    pinned = fit_bernstein_weights(l, y, degree=4, cable_norm_m=0.01, value_at_zero=0.0)
    assert pinned == pytest.approx(w, abs=1e-12)


@pytest.mark.parametrize(
    ("field", "scale", "words"),
    [
        ("length_m", 1e3, "length_m must be at most 0.5 m"),
        ("outer_diameter_m", 1e3, "outer_diameter_m must be at most 0.5 m"),
        ("cable_max_m", 1e3, "cable_max_m must be at most 0.1 m"),
        ("cable_norm_m", 1e3, "cable_norm_m must be at most 0.1 m"),
        ("x_coeffs", 1e3, r"x_coeffs/z_coeffs must be at most 0.175 m \(5 x length_m\)"),
        ("z_coeffs", 1e3, r"x_coeffs/z_coeffs must be at most"),
    ],
)
def test_a_parameter_in_millimetres_is_refused_naming_it(field, scale, words):
    """A file's 35.0 for a 35 mm CDM, or 5.0 for a 5 mm cable, ran (a 1 m cable joint limit)."""
    params = default_cdm().params
    value = getattr(params, field)
    wrong = np.asarray(value) * scale if isinstance(value, np.ndarray) else value * scale
    with pytest.raises(InvalidInputError, match=words + r".*millimetres where metres"):
        dataclasses.replace(params, **{field: wrong})


@pytest.mark.parametrize("seed", [1, 3])
def test_a_fit_from_a_pretensioned_cable_is_plausible_whatever_its_weights(seed):
    """Samples from 4 mm of cable on: weights up to 2.4 m extrapolate, the curves do not.

    The bound on the weights themselves refused these sound fits as "millimetres".
    """
    from tandem.calibration import fit_cdm
    from tandem.sim.calibration_data import cdm_samples

    cable, tips = cdm_samples(np.random.default_rng(seed))
    keep = cable >= 0.004  # [m]
    params = fit_cdm(cable[keep], tips[keep]).params  # (refused here before)
    assert params.cable_min_m >= 0.004
    dataclasses.replace(default_cdm().params, length_m=0.3)  # a long CDM: accepted
