"""ArmParams: exact TOML round trips, the seeds' published numbers, and validation messages."""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

from sysid.errors import FileFormatError, ParameterError
from sysid.fileio import atomic_write_text
from sysid.model.params import Actuation, ArmParams, arm_001, arm_002, tendon_arm_002_stiffness


def awkward_arm() -> ArmParams:
    """Values whose decimal forms are long or unusual, to catch any loss of precision."""
    return ArmParams(
        n_segments=3,
        lengths=[0.1 + 0.2, 1 / 3, np.nextafter(0.05, 1.0)],
        masses=[0.0, 1e-300, 2.0 / 7.0],
        stiffness=[0.56, math.pi, 1e12],
        damping=[0.0, 0.1066, 5e-324],
        actuation=Actuation(
            kind="segment_torque",
            gain=[1.6e-4, -2.4e-4, 1 / 9],
            gamma=[0.1, 0.25, 0.0],
            dead_time=[0.015, 0.0, 1e-3 / 3],
            command_unit="tick",
        ),
        gravity=(1 / 3, -9.80665),
        name='arm "β" \\ with\ttabs\nand lines\r\x01',
    )


def assert_bitwise_equal(a: ArmParams, b: ArmParams) -> None:
    assert a == b
    for field in ("lengths", "masses", "stiffness", "damping"):
        np.testing.assert_array_equal(getattr(a, field).view(np.int64), getattr(b, field).view(np.int64))
    for field in ("gain", "gamma", "dead_time"):
        np.testing.assert_array_equal(getattr(a.actuation, field).view(np.int64),
                                      getattr(b.actuation, field).view(np.int64))


# ---------------------------------------------------------------------- round trips
@pytest.mark.parametrize("make", [arm_001, arm_002, awkward_arm, lambda: arm_002(gravity=None)])
def test_toml_round_trip_is_exact(make):
    params = make()
    text = params.to_toml()
    tomllib.loads(text)  # valid TOML for a reader other than ours
    assert_bitwise_equal(ArmParams.from_toml(text), params)


def test_toml_round_trip_through_a_file(tmp_path):
    params = awkward_arm()
    extra = {"provenance": {"inputs": ["step_300.mcap"], "seed": 7}, "metrics": {"vaf": 0.97}}
    path = atomic_write_text(tmp_path / "params.toml", params.to_toml(extra=extra))
    loaded = ArmParams.load(path)
    assert_bitwise_equal(loaded, params)
    doc = tomllib.loads(path.read_text(encoding="utf-8"))
    assert doc["provenance"]["seed"] == 7 and doc["format_version"] == 1
    assert doc["arm"]["stiffness_Nm_per_rad"] == params.stiffness.tolist()  # keys carry units


def test_replace_validates_again():
    params = arm_001()
    stiffer = params.replace(stiffness=0.8, actuation_gamma=[0.2] * 5)
    assert float(stiffer.stiffness[2]) == 0.8 and float(stiffer.actuation.gamma[1]) == 0.2
    assert float(params.stiffness[2]) == 0.56  # the original is untouched (frozen)
    with pytest.raises(ParameterError, match="stiffness"):
        params.replace(stiffness=-1.0)


# ---------------------------------------------------------------------- the seeds' numbers
def test_arm_001_matches_the_identified_values_of_001():
    p = arm_001()  # 001 §IV-A/B: five segments of 6.3 cm, 0.034 kg, level plane
    assert p.n_segments == 5 and p.gravity is None
    np.testing.assert_array_equal(p.lengths, 0.063)
    np.testing.assert_array_equal(p.masses, 0.034)
    np.testing.assert_array_equal(p.stiffness, 0.56)
    np.testing.assert_array_equal(p.damping, 0.1066)
    assert p.actuation.kind == "segment_torque" and p.actuation.command_unit == "tick"
    # alpha = 1e-3 [0.16, 0.24, 0.2, 0.25, 0.23]: one multiplication, rounding only
    np.testing.assert_allclose(p.actuation.gain, [0.16e-3, 0.24e-3, 0.2e-3, 0.25e-3, 0.23e-3], rtol=1e-15)
    np.testing.assert_array_equal(p.actuation.gamma, [0.1, 0.25, 0.1, 0.1, 0.1])


def test_arm_002_matches_table_2_of_002():
    p = arm_002()
    assert p.n_segments == 6 and p.gravity == (0.0, -9.81)
    assert p.lengths.sum() == pytest.approx(0.5, rel=1e-15)  # L_total = 500 mm
    # ring section R = 50 mm, r = 25 mm; E = 7.32e5 Pa, E mu = 36.6e3 Pa s; k = E I / l, d = E mu I / l
    second_moment = math.pi / 4 * (0.05**4 - 0.025**4)
    np.testing.assert_allclose(p.stiffness, 7.32e5 * second_moment / (0.5 / 6), rtol=1e-14)
    np.testing.assert_allclose(p.damping, 36.6e3 * second_moment / (0.5 / 6), rtol=1e-14)
    assert p.stiffness[0] == pytest.approx(40.42, abs=0.01)  # worked by hand: 3.3686 N m^2 / 0.0833 m
    assert p.actuation.kind == "tendon"
    np.testing.assert_array_equal(p.actuation.tendon_offset, 0.025)  # r_cable = 25 mm
    assert p.actuation.tendon_end_segment == (2, 4, 6)  # pairs end at disks 2, 4, 6
    # 002 gives no density: the assumed 1070 kg/m^3 ring of one segment's length
    np.testing.assert_allclose(p.masses, 1070 * math.pi * (0.05**2 - 0.025**2) * 0.5 / 6, rtol=1e-14)
    assert tendon_arm_002_stiffness(young_modulus_pa=2 * 7.32e5)[0] == pytest.approx(2 * p.stiffness[0], rel=1e-15)


# ---------------------------------------------------------------------- validation
def base_kwargs(**changes):
    kw = dict(
        n_segments=2,
        lengths=0.1,
        masses=0.02,
        stiffness=0.5,
        damping=0.05,
        actuation=Actuation(kind="segment_torque", gain=[1.0, 1.0], gamma=[0.1, 0.1]),
    )
    kw.update(changes)
    return kw


@pytest.mark.parametrize(("changes", "match"), [
    ({"stiffness": [0.5, -0.1]}, r"stiffness: expected > 0 N m/rad, got .*-0.1.* at index 1"),
    ({"stiffness": 0.0}, r"stiffness: expected > 0"),
    ({"damping": -0.01}, r"damping: expected >= 0"),
    ({"masses": [0.02, np.nan]}, r"masses: must be finite"),
    ({"lengths": [0.1, 0.1, 0.1]}, r"lengths: expected one value or 2 values"),
    ({"lengths": ["long", "short"]}, r"lengths: expected"),
    ({"n_segments": 0}, r"n_segments: expected an integer >= 1"),
    ({"gravity": (0.0, -9.81, 0.0)}, r"gravity: expected None"),
    ({"gravity": (np.nan, 0.0)}, r"gravity: expected None"),
    ({"gravity": "down"}, r"gravity: expected None"),
    ({"actuation": Actuation(kind="segment_torque", gain=[1.0, 1.0, 1.0], gamma=0.1)}, r"actuation.gain"),
    ({"actuation": "torque"}, r"actuation: expected an Actuation"),
    ({"name": 5}, r"name: expected a string"),
])
def test_bad_arm_params_are_rejected_naming_the_field(changes, match):
    with pytest.raises(ParameterError, match=match):
        ArmParams(**base_kwargs(**changes))


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"kind": "pneumatic", "gain": 1.0, "gamma": 0.1}, r"actuation.kind"),
    ({"kind": "segment_torque", "gain": [1.0, 1.0], "gamma": [0.1, -0.2]}, r"actuation.gamma: expected >= 0 s"),
    ({"kind": "segment_torque", "gain": [1.0, 1.0], "gamma": [0.1, 0.2, 0.3]}, r"actuation.gamma"),
    ({"kind": "segment_torque", "gain": [1.0], "gamma": 0.0, "dead_time": -1e-3}, r"actuation.dead_time"),
    ({"kind": "tendon", "gain": [1.0], "gamma": 0.0}, r"tendon_offset"),
    ({"kind": "tendon", "gain": [1.0], "gamma": 0.0, "tendon_offset": [0.0], "tendon_end_segment": [1]},
     r"actuation.tendon_offset: expected > 0 m"),
    ({"kind": "tendon", "gain": [1.0], "gamma": 0.0, "tendon_offset": [0.02], "tendon_end_segment": [1, 2]},
     r"actuation.tendon_end_segment: expected 1 segment numbers"),
    ({"kind": "tendon", "gain": [1.0], "gamma": 0.0, "tendon_offset": [0.02], "tendon_end_segment": [1.5]},
     r"actuation.tendon_end_segment: expected whole"),
    ({"kind": "segment_torque", "gain": [1.0], "gamma": 0.0, "tendon_offset": [0.02]}, r"tendon_offset"),
    ({"kind": "segment_torque", "gain": [1.0], "gamma": 0.0, "command_unit": ""}, r"actuation.command_unit"),
])
def test_bad_actuation_is_rejected_naming_the_field(kwargs, match):
    with pytest.raises(ParameterError, match=match):
        Actuation(**kwargs)


@pytest.mark.parametrize("end", [0, 7])
def test_tendon_end_segment_out_of_range(end):
    act = Actuation(kind="tendon", gain=[1.0, 1.0], gamma=0.0, tendon_offset=0.025, tendon_end_segment=[2, end])
    with pytest.raises(ParameterError, match=r"actuation.tendon_end_segment: segment numbers are 1..6, got"):
        arm_002().replace(actuation=act)


@pytest.mark.parametrize(("version", "match"), [
    (2, r"format_version 2 is not supported"),
    (0, r"format_version 0 is not supported"),
    ("1", r"format_version '1' is not supported"),
    (True, r"format_version True is not supported"),
    (None, r"no format_version key"),
])
def test_wrong_format_version_is_rejected(version, match):
    doc = arm_001().to_toml_dict()
    if version is None:
        del doc["format_version"]
    else:
        doc["format_version"] = version
    with pytest.raises(FileFormatError, match=match):
        ArmParams.from_toml_dict(doc, source="params.toml")


def test_broken_files_raise_file_format_errors(tmp_path):
    doc = arm_001().to_toml_dict()
    del doc["arm"]["stiffness_Nm_per_rad"]
    with pytest.raises(FileFormatError, match=r"missing key 'stiffness_Nm_per_rad'"):
        ArmParams.from_toml_dict(doc)
    with pytest.raises(FileFormatError, match=r"must be tables"):
        ArmParams.from_toml_dict({"format_version": 1, "arm": 5})
    with pytest.raises(FileFormatError, match=r"not valid TOML"):
        ArmParams.from_toml("format_version = = 1")
    with pytest.raises(FileFormatError, match=r"no such params file"):
        ArmParams.load(tmp_path / "missing.toml")
    # a value of the wrong sign inside a file is a parameter error naming the field
    bad = arm_001().to_toml().replace("stiffness_Nm_per_rad = [0.56", "stiffness_Nm_per_rad = [-0.56")
    with pytest.raises(ParameterError, match=r"stiffness"):
        ArmParams.from_toml(bad)
