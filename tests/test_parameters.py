"""Tests of mpcarm.arm.parameters: validation, TOML round trip, immutability."""

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

import mpcarm
from mpcarm import ArmParameters, MpcarmError, ParameterError
from mpcarm.arm.parameters import FIELDS

REPO = Path(__file__).resolve().parent.parent
DEFAULT_TOML = REPO / "problems" / "arms" / "default.toml"
ARRAY_FIELDS = ["masses", "coms", "inertias", "q_min", "q_max", "qd_max", "tau_max"]


@pytest.fixture(scope="module")
def default():
    return ArmParameters.default()


def _raises_parameter_error(field, func, *args, **kwargs):
    """Call ``func`` and check it raises a ParameterError whose ``.field`` is ``field``."""
    with pytest.raises(ParameterError) as info:
        func(*args, **kwargs)
    err = info.value
    assert isinstance(err, ValueError)
    assert isinstance(err, MpcarmError)
    assert err.field == field, f"field {err.field!r} != {field!r} ({err})"
    assert field in str(err)
    return err


# -- the default set -----------------------------------------------------------------------
def test_default_validates(default):
    assert isinstance(default, ArmParameters)
    # Rebuilding from its own dictionary re-runs every check.
    assert ArmParameters.from_dict(default.to_dict()) == default


def test_default_total_mass_about_12_kg(default):
    assert 11.0 < default.total_mass < 13.0
    assert default.payload == 0.0
    assert default.total_mass == pytest.approx(float(np.sum(default.masses)))


def test_default_shapes_and_types(default):
    for name in ("h0", "l1", "l2", "l3", "l4", "l5", "l6", "payload"):
        assert type(getattr(default, name)) is float
    assert default.masses.shape == (5,)
    assert default.coms.shape == (5, 3)
    assert default.inertias.shape == (5, 3, 3)
    for name in ("q_min", "q_max", "qd_max", "tau_max"):
        assert getattr(default, name).shape == (5,)
    assert np.all(default.q_min < default.q_max)


def test_default_matches_committed_toml(default):
    assert DEFAULT_TOML.is_file(), "problems/arms/default.toml is missing"
    assert ArmParameters.load(DEFAULT_TOML) == default
    assert ArmParameters.load(str(DEFAULT_TOML)) == default


def test_total_mass_counts_payload(default):
    assert default.replace(payload=0.25).total_mass == pytest.approx(default.total_mass + 0.25)


# -- TOML round trip -----------------------------------------------------------------------
def test_save_load_round_trip(tmp_path, default):
    path = tmp_path / "arm.toml"
    default.save(path)
    loaded = ArmParameters.load(path)
    assert loaded == default
    for name in FIELDS:  # bit-exact, not just close
        np.testing.assert_array_equal(getattr(loaded, name), getattr(default, name))
    assert not (tmp_path / "arm.toml.tmp").exists()


def test_save_load_round_trip_modified(tmp_path, default):
    rng = np.random.default_rng(1)
    changed = default.replace(
        l2=0.3 + rng.uniform(0, 0.1),
        masses=default.masses * rng.uniform(0.5, 1.5, 5),
        coms=default.coms + rng.uniform(-0.01, 0.01, (5, 3)),
        payload=0.123456789,
    )
    path = tmp_path / "changed.toml"
    changed.save(path)
    loaded = ArmParameters.load(path)
    assert loaded == changed
    assert loaded != default
    # Saving again over an existing file works and keeps the content.
    loaded.save(path)
    assert ArmParameters.load(path) == changed


def test_payload_is_optional_in_dict(default):
    data = default.to_dict()
    del data["payload"]
    assert ArmParameters.from_dict(data).payload == 0.0


def test_equality(default):
    assert default == ArmParameters.default()
    assert default != default.replace(l1=0.25)
    assert (default == "not parameters") is False


# -- errors --------------------------------------------------------------------------------
def _dict_with(default, **changes):
    data = default.to_dict()
    data.update(changes)
    return data


def test_unknown_key(default):
    data = _dict_with(default, wheel_radius=0.1)
    _raises_parameter_error("wheel_radius", ArmParameters.from_dict, data)


@pytest.mark.parametrize("name", ["h0", "l3", "masses", "inertias", "tau_max"])
def test_missing_key(default, name):
    data = default.to_dict()
    del data[name]
    _raises_parameter_error(name, ArmParameters.from_dict, data)


def test_not_a_table():
    _raises_parameter_error("arm", ArmParameters.from_dict, [1, 2, 3])


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("masses", np.ones(4)),
        ("masses", np.ones((5, 1))),
        ("coms", np.zeros((5, 2))),
        ("coms", np.zeros(15)),
        ("inertias", np.tile(np.eye(3), (4, 1, 1))),
        ("inertias", np.ones((5, 9))),
        ("q_min", -np.ones(6)),
        ("qd_max", 1.0),
    ],
)
def test_wrong_shape(default, name, value):
    _raises_parameter_error(name, default.replace, **{name: value})


def test_non_numeric_array(default):
    _raises_parameter_error("masses", default.replace, masses=["a", "b", "c", "d", "e"])


@pytest.mark.parametrize("value", ["0.1", None, True, [0.1]])
def test_non_numeric_scalar(default, value):
    _raises_parameter_error("l2", default.replace, l2=value)


@pytest.mark.parametrize("bad", [0.0, -1.0])
def test_non_positive_mass(default, bad):
    masses = default.masses.copy()
    masses[2] = bad
    _raises_parameter_error("masses[2]", default.replace, masses=masses)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_scalar(default, bad):
    _raises_parameter_error("l2", default.replace, l2=bad)
    _raises_parameter_error("payload", default.replace, payload=bad)


@pytest.mark.parametrize("name", ARRAY_FIELDS)
def test_nan_in_array(default, name):
    arr = np.array(getattr(default, name))
    arr.flat[1] = math.nan
    _raises_parameter_error(name, default.replace, **{name: arr})


@pytest.mark.parametrize("name", ["l1", "l2", "l3", "l4"])
def test_non_positive_length(default, name):
    _raises_parameter_error(name, default.replace, **{name: 0.0})


@pytest.mark.parametrize("name", ["h0", "l5", "l6"])
def test_negative_offset(default, name):
    _raises_parameter_error(name, default.replace, **{name: -0.01})
    default.replace(**{name: 0.0})  # zero is allowed


def _with_inertia(default, i, inertia):
    inertias = default.inertias.copy()
    inertias[i] = inertia
    return inertias


def test_non_symmetric_inertia(default):
    bad = np.diag([0.02, 0.02, 0.01])
    bad[0, 1] = 1e-3
    _raises_parameter_error("inertias[1]", default.replace, inertias=_with_inertia(default, 1, bad))


@pytest.mark.parametrize(
    "bad",
    [np.diag([1.0, 1.0, 0.0]), np.diag([1.0, 1.0, -0.5]), -np.eye(3), np.zeros((3, 3)),
     np.array([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]])],
)
def test_non_positive_definite_inertia(default, bad):
    _raises_parameter_error("inertias[3]", default.replace, inertias=_with_inertia(default, 3, bad))


@pytest.mark.parametrize("diag", [(1.0, 1.0, 3.0), (3.0, 1.0, 1.0), (0.01, 0.05, 0.02)])
def test_triangle_inequality(default, diag):
    rng = np.random.default_rng(0)
    R, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    for bad in (np.diag(diag), R @ np.diag(diag) @ R.T):
        bad = 0.5 * (bad + bad.T)
        inertias = _with_inertia(default, 0, bad)
        _raises_parameter_error("inertias[0]", default.replace, inertias=inertias)


def test_triangle_inequality_boundary_is_allowed(default):
    # I1 + I2 == I3 is a flat plate: physical, so it must be accepted.
    default.replace(inertias=_with_inertia(default, 4, np.diag([0.01, 0.02, 0.03])))


@pytest.mark.parametrize("delta", [0.0, 0.5])
def test_inverted_joint_range(default, delta):
    q_min = default.q_min.copy()
    q_min[1] = default.q_max[1] + delta
    _raises_parameter_error("q_min[1]", default.replace, q_min=q_min)


@pytest.mark.parametrize("name", ["qd_max", "tau_max"])
@pytest.mark.parametrize("bad", [0.0, -1.0])
def test_non_positive_limits(default, name, bad):
    arr = getattr(default, name).copy()
    arr[4] = bad
    _raises_parameter_error(f"{name}[4]", default.replace, **{name: arr})


def test_negative_payload(default):
    _raises_parameter_error("payload", default.replace, payload=-0.1)
    assert default.replace(payload=0.0).payload == 0.0


def test_invalid_toml_file(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text("h0 = 0.1\nmasses = [1.0, 2.0\n")
    err = _raises_parameter_error("file", ArmParameters.load, path)
    assert err.__cause__ is not None


def test_non_utf8_toml_file(tmp_path):
    path = tmp_path / "latin1.toml"
    path.write_bytes(b"h0 = 0.1 # h\xf6he\n")
    _raises_parameter_error("file", ArmParameters.load, path)


def test_directory_instead_of_file(tmp_path):
    _raises_parameter_error("file", ArmParameters.load, tmp_path)


def test_missing_file(tmp_path):
    _raises_parameter_error("file", ArmParameters.load, tmp_path / "nope.toml")


def test_toml_with_unknown_key(tmp_path, default):
    path = tmp_path / "arm.toml"
    default.save(path)
    path.write_text(path.read_text() + "colour = 'red'\n")
    _raises_parameter_error("colour", ArmParameters.load, path)


def test_toml_with_bad_value(tmp_path, default):
    path = tmp_path / "arm.toml"
    default.save(path)
    text = path.read_text().replace("payload = 0.0", "payload = -2.0")
    path.write_text(text)
    _raises_parameter_error("payload", ArmParameters.load, path)


def test_exported_from_package():
    assert mpcarm.ParameterError is ParameterError
    assert issubclass(ParameterError, ValueError)
    assert issubclass(ParameterError, MpcarmError)


# -- immutability --------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["h0", "l2", "masses", "payload"])
def test_fields_cannot_be_assigned(default, name):
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(default, name, getattr(default, name))


@pytest.mark.parametrize("name", ARRAY_FIELDS)
def test_arrays_are_read_only(name):
    params = ArmParameters.default()
    arr = getattr(params, name)
    assert not arr.flags.writeable
    with pytest.raises(ValueError, match="read-only"):
        arr[...] = 0.0
    np.testing.assert_array_equal(getattr(params, name), getattr(ArmParameters.default(), name))


def test_input_arrays_are_copied(default):
    masses = default.masses.copy()
    params = default.replace(masses=masses)
    masses[0] = 99.0
    assert params.masses[0] == default.masses[0]


def test_replace_returns_new_object(default):
    other = default.replace(l2=0.4)
    assert other.l2 == 0.4
    assert default.l2 == 0.33
    assert other is not default


def test_not_hashable(default):
    with pytest.raises(TypeError):
        hash(default)
