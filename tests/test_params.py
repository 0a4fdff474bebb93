import dataclasses

import numpy as np
import pytest

from mocaplab.errors import ConfigError, ShapeError
from mocaplab.params import Covariance, Parameter, ParameterSet


@pytest.fixture
def limbs():
    """Lengths, radii and an angle: some free, some fixed, one bounded, one shared."""
    return ParameterSet([
        Parameter("thigh.length", 0.42, lower=0.3, upper=0.6),
        Parameter("knee.angle", 0.2, lower=-0.1, upper=2.6),
        Parameter("thigh.radius", 0.07, vary=False),
        Parameter("other_thigh.length", follows="thigh.length"),
        Parameter("shin.length", 0.40),
        Parameter("half_shin", follows="shin.length", factor=0.5),
    ])


def test_the_free_vector_holds_the_varying_unshared_parameters_in_order(limbs):
    assert limbs.free == ("thigh.length", "knee.angle", "shin.length")
    assert limbs.size == 3 and len(limbs) == 6
    assert limbs.names[3] == "other_thigh.length"
    assert "half_shin" in limbs and "shoulder" not in limbs
    assert [p.name for p in limbs] == list(limbs.names)
    np.testing.assert_array_equal(limbs.pack(), [0.42, 0.2, 0.40])


def test_round_trips(limbs, rng):
    x = np.array([0.5, 1.3, 0.37])
    values = limbs.unpack(x)
    np.testing.assert_array_equal(limbs.pack(values), x)
    assert limbs.updated(x).unpack(limbs.updated(x).pack()) == values
    assert limbs.updated(limbs.pack()) == limbs
    y = rng.uniform([0.3, -0.1, 0.0], [0.6, 2.6, 1.0])
    np.testing.assert_array_equal(limbs.updated(y).pack(), y)
    # the fast path of a solver's loop gives exactly the new set's values
    assert limbs.values_at(y) == limbs.updated(y).values
    assert limbs.values_at(x)["half_shin"] == 0.5 * 0.37 and limbs.values_at(x)["thigh.radius"] == 0.07
    with pytest.raises(ShapeError):
        limbs.values_at([0.5, np.nan, 0.3])


def test_fixed_parameters_stay_fixed(limbs):
    values = limbs.unpack([0.5, 1.3, 0.37])
    assert values["thigh.radius"] == 0.07
    # a fixed parameter's value is not an unknown: passing one changes nothing in the vector
    np.testing.assert_array_equal(limbs.pack({"thigh.radius": 9.0}), limbs.pack())
    freed = limbs.set("thigh.radius", vary=True)
    assert freed.free == ("thigh.length", "knee.angle", "thigh.radius", "shin.length")
    fixed = limbs.set("knee.angle", "shin.length", vary=False)
    assert fixed.free == ("thigh.length",)
    assert fixed.unpack([0.33])["knee.angle"] == 0.2
    assert limbs.free == ("thigh.length", "knee.angle", "shin.length")  # sets are immutable


def test_shared_parameters_follow_by_name(limbs):
    values = limbs.unpack([0.5, 1.3, 0.37])
    assert values["other_thigh.length"] == 0.5
    assert values["half_shin"] == pytest.approx(0.185)
    assert limbs["half_shin"].value == pytest.approx(0.2)  # set consistent from the start
    assert limbs["half_shin"].shared and not limbs["shin.length"].shared
    J = limbs.jacobian(["other_thigh.length", "half_shin", "thigh.radius", "knee.angle"]).toarray()
    np.testing.assert_array_equal(J, [[1, 0, 0], [0, 0, 0.5], [0, 0, 0], [0, 1, 0]])
    # the Jacobian moves named values exactly as unpack does (the map is linear)
    dx = np.array([0.01, -0.2, 0.03])
    names = limbs.names
    full = np.array([limbs.values[n] for n in names]) + limbs.jacobian() @ dx
    np.testing.assert_allclose(full, [limbs.unpack(limbs.pack() + dx)[n] for n in names],
                               rtol=1e-15)
    # following a fixed parameter: fixed too
    held = limbs.set("shin.length", vary=False)
    assert "half_shin" not in held.free and held.jacobian(["half_shin"]).nnz == 0


def test_chained_or_missing_shared_parameters_are_refused():
    with pytest.raises(ConfigError, match="follows 'b', which itself follows 'a'"):
        ParameterSet([Parameter("a", 1.0), Parameter("b", follows="a"), Parameter("c", follows="b")])
    with pytest.raises(ConfigError, match="follows 'z', which is not in the set"):
        ParameterSet([Parameter("a", 1.0), Parameter("b", follows="z")])
    with pytest.raises(ConfigError, match="follows must name another parameter"):
        Parameter("a", follows="a")
    with pytest.raises(ConfigError, match="fix 'a' instead"):
        Parameter("b", follows="a", vary=False)
    with pytest.raises(ConfigError, match="bound that one instead"):
        Parameter("b", follows="a", lower=0.0)


def test_bounds_for_scipy(limbs):
    lower, upper = limbs.bounds()
    np.testing.assert_array_equal(lower, [0.3, -0.1, -np.inf])
    np.testing.assert_array_equal(upper, [0.6, 2.6, np.inf])
    from scipy.optimize import least_squares

    # the solver honours them: the best thigh length (0.8) is out of range
    ps = ParameterSet([Parameter("thigh.length", 0.42, lower=0.3, upper=0.6),
                       Parameter("shin.length", 0.4)])
    fit = least_squares(lambda x: [x[0] - 0.8, x[1] - 0.45], ps.pack(), bounds=ps.bounds())
    values = ps.unpack(fit.x)
    assert values["thigh.length"] == pytest.approx(0.6) and values["shin.length"] == pytest.approx(0.45)


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"value": 1.0, "lower": 2.0, "upper": 1.0}, "lower bound 2.0 is above the upper bound 1.0"),
    ({"value": 3.0, "lower": 0.0, "upper": 1.0}, r"value 3.0 is outside its bounds \[0.0, 1.0\]"),
    ({"value": 1.0, "lower": float("nan")}, "bounds must be numbers"),
    ({"value": float("nan")}, "value must be finite"),
    ({"value": "a lot"}, "value must be a number"),
    ({}, "value must be finite"),
])
def test_bad_values_and_bounds_are_config_errors(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        Parameter("p", **kwargs)


def test_unknown_names_are_config_errors(limbs):
    with pytest.raises(ConfigError, match=r"unknown parameter 'hip' \(the set has 6: thigh.length"):
        limbs["hip"]
    with pytest.raises(ConfigError, match="unknown parameter 'hip'"):
        limbs.pack({"hip": 1.0})
    with pytest.raises(ConfigError, match="unknown parameter 'hip'"):
        limbs.set("hip", vary=False)
    with pytest.raises(ConfigError, match="unknown parameter 'hip'"):
        limbs.jacobian(["hip"])
    with pytest.raises(ConfigError, match="unknown field"):
        limbs.set("knee.angle", fixed=True)
    with pytest.raises(ConfigError, match="names must be unique, repeated: a"):
        ParameterSet([Parameter("a", 1.0), Parameter("a", 2.0)])
    with pytest.raises(ConfigError, match="parameter name"):
        Parameter("", 1.0)
    with pytest.raises(ConfigError, match="expected Parameter objects"):
        ParameterSet([("a", 1.0)])


def test_vectors_of_the_wrong_length_or_not_finite_are_shape_errors(limbs):
    with pytest.raises(ShapeError, match=r"x: expected shape \(3,\)"):
        limbs.unpack([1.0, 2.0])
    with pytest.raises(ShapeError, match="finite"):
        limbs.unpack([0.4, np.nan, 0.3])
    with pytest.raises(ConfigError, match="outside its bounds"):
        limbs.updated([0.9, 0.0, 0.3])  # thigh length beyond its upper bound
    with pytest.raises(ConfigError, match="finite"):
        limbs.pack({"shin.length": np.inf})


def test_covariance_by_name_against_a_hand_built_matrix(limbs):
    s = np.array([0.01, 0.2, 0.03])
    rho = np.array([[1.0, 0.5, -0.3], [0.5, 1.0, 0.0], [-0.3, 0.0, 1.0]])
    m = rho * np.outer(s, s)
    cov = limbs.covariance(m)
    assert cov.names == limbs.free
    assert cov.matrix is not None and np.array_equal(cov.matrix, m)
    assert cov.std("knee.angle") == pytest.approx(0.2)
    assert cov.corr("thigh.length", "shin.length") == pytest.approx(-0.3)
    assert cov.corr("shin.length", "thigh.length") == pytest.approx(-0.3)
    assert cov.corr("knee.angle", "knee.angle") == pytest.approx(1.0)
    np.testing.assert_allclose(cov.stds, s)
    np.testing.assert_allclose(cov.correlation, rho)
    assert cov.index("shin.length") == 2
    # shared parameters through their factor, fixed ones with zero variance
    more = limbs.covariance(m, ["half_shin", "other_thigh.length", "thigh.radius"])
    assert more.std("half_shin") == pytest.approx(0.015)
    assert more.corr("half_shin", "other_thigh.length") == pytest.approx(-0.3)
    assert more.std("thigh.radius") == 0.0 and np.isnan(more.corr("thigh.radius", "half_shin"))
    assert np.isnan(more.correlation[2, 0]) and more.correlation[0, 0] == pytest.approx(1.0)
    with pytest.raises(ConfigError, match="covariance: unknown parameter 'hip'"):
        cov.std("hip")
    with pytest.raises(ShapeError, match=r"matrix: expected shape \(3, 3\)"):
        limbs.covariance(np.eye(2))
    with pytest.raises(ConfigError, match="unique"):
        Covariance(("a", "a"), np.eye(2))


def test_parameters_are_frozen(limbs):
    with pytest.raises(dataclasses.FrozenInstanceError):
        limbs["knee.angle"].value = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        limbs.parameters = ()
