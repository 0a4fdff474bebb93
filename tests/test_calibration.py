import numpy as np
import pytest

from data_synth import StudioTruth
from data_synth.bar import bar_positions
from data_synth.cameras import studio_rig
from data_synth.config import BarConfig, CameraConfig
from mocaplab.calibration import (
    BarObservations,
    CalibrationConfig,
    CalibrationError,
    bar_observations,
    bundle_adjust,
    camera_from_vector,
    correlation_warnings,
    initial_rig,
    project_camera_jacobian,
    vector_from_camera,
)
from mocaplab.camera import Camera
from mocaplab.dataset import MemoryDataset
from mocaplab.geometry import intersect
from mocaplab.stages import CalibrationStageConfig, run_calibration


@pytest.fixture(scope="module")
def scene():
    """A studio rig and 80 bar positions, projected exactly."""
    rng = np.random.default_rng(7)
    rig, _, _ = studio_rig(CameraConfig(), rng)
    X = bar_positions(BarConfig(positions=80), rig, rng)
    xy = np.stack([c.project(X.reshape(-1, 3)).reshape(-1, 2, 2) for c in rig])
    return rig, X, xy


def noisy_obs(scene, sigma, rng):
    rig, _, xy = scene
    out = xy + rng.normal(0, sigma, xy.shape)
    return BarObservations(out, 1.0, tuple(rig.names))


def test_camera_jacobian_matches_finite_differences(rng):
    cam = Camera("c", 768, 576, 910.0, 905.0, 380.0, 290.0, (-0.1, 0.05, 3e-4, -2e-4, 0.01),
                 (0.1, -0.2, 0.05), (0.3, -0.1, 3.2))
    X = rng.uniform(-0.8, 0.8, (40, 3))
    _, J, JX = project_camera_jacobian(cam, X)
    v = vector_from_camera(cam)
    for k in range(15):
        h = 1e-7 * max(1.0, abs(v[k]))
        d = np.zeros(15)
        d[k] = h
        num = (camera_from_vector(cam, v + d).project(X)
               - camera_from_vector(cam, v - d).project(X)) / (2 * h)
        assert np.allclose(J[:, :, k], num, rtol=1e-5, atol=1e-5 * np.abs(num).max() + 1e-9), k
    _, JXref = cam.project_with_jacobian(X)
    assert np.allclose(JX, JXref)


def test_bundle_adjustment_recovers_the_rig(scene, rng):
    rig = scene[0]
    sigma = 0.05
    obs = noisy_obs(scene, sigma, rng)
    init = initial_rig(obs, [c.size for c in rig], 880.0)
    cal = bundle_adjust(obs, init, CalibrationConfig(sigma_px=sigma, sigma_length=1e-4))
    assert cal.success
    assert 0.85 < cal.sigma0 < 1.15  # the model explains the data down to the noise
    for name in rig.names:
        est, tru = cal.rig[name], rig[name]
        assert abs(est.fx - tru.fx) < 3.5 * cal.std_of(name, "f")
        assert abs(est.fx - tru.fx) / tru.fx < 1.5e-3
        assert abs(est.cx - tru.cx) < 3.5 * cal.std_of(name, "cx")
        assert abs(est.dist[0] - tru.dist[0]) < 3.5 * cal.std_of(name, "k1")
    # the rig measures: fresh points, triangulated, match the truth up to a similarity
    from mocaplab.evaluate import similarity_transform

    P = rng.uniform([-1, -0.5, 0.2], [1, 0.5, 1.8], (200, 3))
    xy = rig.project(P) + rng.normal(0, sigma, (3, 200, 2))
    Q = intersect(cal.rig, xy).xyz
    s, R, t = similarity_transform(Q, P)
    err = np.linalg.norm(s * Q @ R.T + t - P, axis=1)
    assert 1e-5 < np.sqrt(np.mean(err**2)) < 1e-3
    assert abs(s - 1) < 1e-3  # the bar gave the scale
    L = cal.bar_lengths[np.isfinite(cal.bar_lengths)]
    assert abs(L.mean() - 1.0) < 1e-4 and 1e-6 < L.std() < 1e-3
    rms = cal.reprojection_rms()
    assert all(0.03 < v < 0.08 for v in rms.values())  # noise was there, and explained


def test_data_snooping_finds_gross_errors(scene, rng):
    rig, _, _ = scene
    obs = noisy_obs(scene, 0.05, rng)
    bad = [(0, 3, 0), (1, 10, 1), (2, 22, 0), (0, 40, 1), (1, 55, 0)]
    xy = obs.xy.copy()
    for c, p, k in bad:
        xy[c, p, k] += [2.5, -1.5]
    obs = BarObservations(xy, 1.0, obs.names)
    init = initial_rig(obs, [c.size for c in rig], 900.0)
    cal = bundle_adjust(obs, init, CalibrationConfig(sigma_px=0.05))
    for c, p, k in bad:
        assert cal.rejected[c, p, k]
    assert cal.rejected.sum() <= len(bad) + 3
    assert 0.8 < cal.sigma0 < 1.2
    none = bundle_adjust(obs, init, CalibrationConfig(sigma_px=0.05, snooping=False))
    assert none.sigma0 > 2.0  # without snooping the outliers spoil the fit


def test_positions_seen_by_two_cameras_are_used(scene, rng):
    rig, _, _ = scene
    obs = noisy_obs(scene, 0.05, rng)
    xy = obs.xy.copy()
    xy[0, :20] = np.nan  # the left camera misses a quarter of the positions
    obs = BarObservations(xy, 1.0, obs.names)
    init = initial_rig(obs, [c.size for c in rig], 900.0)
    cal = bundle_adjust(obs, init, CalibrationConfig(sigma_px=0.05))
    assert np.isfinite(cal.bar_lengths).sum() >= 78
    assert np.isnan(cal.residuals[0, :20]).all()
    assert np.isfinite(cal.residuals[1, :20]).all(axis=-1).mean() >= 0.9


def test_matching_with_approximate_cameras_orders_targets_and_drops_strays(scene, rng):
    rig, _, xy = scene
    dets = []
    for p in range(xy.shape[1]):
        per = []
        for c in range(3):
            d = xy[c, p][rng.permutation(2)]
            if p % 7 == 0:
                d = np.concatenate([d, rng.uniform(0, 500, (1, 2))])  # a stray reflection
            per.append(d)
        dets.append(per)
    obs = bar_observations(dets, 1.0, rig.names, rig=rig)
    X = intersect(rig, obs.xy.reshape(3, -1, 2)).xyz.reshape(-1, 2, 3)
    L = np.linalg.norm(X[:, 0] - X[:, 1], axis=1)
    assert np.nanmax(np.abs(L - 1.0)) < 1e-6  # every pair consistent across cameras
    assert np.isfinite(L).mean() > 0.95


def test_degenerate_input_gives_clear_errors(scene, rng):
    rig, _, _ = scene
    obs = noisy_obs(scene, 0.05, rng)
    with pytest.raises(CalibrationError, match="need 6"):
        bundle_adjust(obs.subset(np.arange(4)), rig)
    xy = obs.xy.copy()
    xy[0, :, 1] = np.nan  # the left camera never sees both targets
    with pytest.raises(CalibrationError, match=r"camera 'left' sees both targets .* only 0"):
        initial_rig(BarObservations(xy, 1.0, obs.names), [c.size for c in rig], 900.0)


def test_planar_bar_positions_are_warned_about(scene, rng):
    rig, X, _ = scene
    Xp = X.copy()
    centre = Xp.mean(axis=1, keepdims=True)
    centre[..., 1] = 0.0  # all bar centres in one vertical plane
    Xp = Xp - Xp.mean(axis=1, keepdims=True) + centre
    xy = np.stack([c.project(Xp.reshape(-1, 3)).reshape(-1, 2, 2) for c in rig])
    obs = BarObservations(xy + rng.normal(0, 0.05, xy.shape), 1.0, tuple(rig.names))
    cal = bundle_adjust(obs, rig, CalibrationConfig(sigma_px=0.05))
    assert any("plane" in w for w in cal.warnings)


def test_wrong_focal_guess_is_never_a_silent_bad_rig(scene, rng):
    rig, _, _ = scene
    obs = noisy_obs(scene, 0.05, rng)
    try:
        init = initial_rig(obs, [c.size for c in rig], 300.0)
        cal = bundle_adjust(obs, init, CalibrationConfig(sigma_px=0.05))
    except CalibrationError as e:
        assert "focal" in str(e)
        return
    # a third of the true focal length: the adjustment still finds the rig
    good = abs(cal.rig["center"].fx / rig["center"].fx - 1) < 3e-3 and cal.sigma0 < 1.5
    assert good or any("focal" in w or "sigma0" in w for w in cal.warnings)


def test_calibration_stage(small_dataset):
    twin = MemoryDataset.from_dataset(small_dataset)  # the stage writes into the twin only
    rep = run_calibration(twin, CalibrationStageConfig(force=True))
    true = StudioTruth.load(small_dataset).rig
    est = twin.load_rig()
    for a, b in zip(est, true, strict=True):
        assert abs(a.fx / b.fx - 1) < 2e-3
    assert rep["positions_used"] > 40 and rep["sigma0"] > 0
    again = run_calibration(twin)
    assert again["key"] == rep["key"] and again["seconds"] == rep["seconds"]  # not recomputed
    saved = twin.load_report("calibration")
    assert saved["wand_score"] == rep["wand_score"]


def test_the_adjustment_result_is_frozen_and_reports_each_round(scene, rng):
    import dataclasses

    from mocaplab.calibration import LMDiagnostics

    rig = scene[0]
    obs = noisy_obs(scene, 0.05, rng)
    xy = obs.xy.copy()
    xy[1, 12, 0] += [3.0, -2.0]  # one gross error: at least two rounds
    obs = BarObservations(xy, 1.0, obs.names)
    cal = bundle_adjust(obs, rig, CalibrationConfig(sigma_px=0.05))
    with pytest.raises(dataclasses.FrozenInstanceError):
        cal.sigma0 = 1.0
    assert isinstance(cal.warnings, tuple)
    assert len(cal.rounds) >= 2 and all(isinstance(r, LMDiagnostics) for r in cal.rounds)
    assert cal.iterations == sum(r.iterations for r in cal.rounds)
    assert (cal.success, cal.message) == (cal.rounds[-1].success, cal.rounds[-1].message)
    for r in cal.rounds:
        h = np.array(r.cost_history)
        assert len(h) >= 1 and np.all(np.diff(h) < 0)  # only decreasing steps are accepted
        assert r.n_observations > r.n_unknowns > len(cal.param_names)
    last = cal.rounds[-1]
    assert last.cost_history[-1] / (last.n_observations - last.n_unknowns) == pytest.approx(
        cal.sigma0**2, rel=1e-12)
    assert cal.rounds[0].cost_history[-1] > 1.5 * last.cost_history[-1]  # the outlier was costly


def test_camera_parameters_by_name(scene, rng):
    from mocaplab.calibration import camera_parameters, perturbed_rig
    from mocaplab.errors import ConfigError

    rig = scene[0]
    ps = camera_parameters(rig)
    assert ps.free[:9] == ("left.rx", "left.ry", "left.rz", "left.tx", "left.ty", "left.tz",
                           "left.f", "left.cx", "left.cy")
    assert "center.rx" not in ps.free and "center.f" in ps.free  # the datum's pose is fixed
    assert ps["left.fy"].value == pytest.approx(rig["left"].fy)
    free = camera_parameters(rig, CalibrationConfig(fixed_aspect=False, principal_point=False,
                                                    distortion=("k2", "k1")))
    assert free.free[6:10] == ("left.fx", "left.fy", "left.k2", "left.k1")
    with pytest.raises(ConfigError, match="unknown term 'k4'"):
        camera_parameters(rig, CalibrationConfig(distortion=("k4",)))
    obs = noisy_obs(scene, 0.05, rng)
    cal = bundle_adjust(obs, rig, CalibrationConfig(sigma_px=0.05, snooping=False))
    assert cal.param_names == cal.parameters.free
    for n, s in zip(cal.param_names, cal.param_std, strict=True):
        assert cal.covariance.std(n) == s
    assert cal.std_of("left", "f") == cal.covariance.std("left.f")
    assert np.isnan(cal.std_of("center", "rx"))
    same = perturbed_rig(cal, np.zeros(len(cal.param_names)))
    assert all(a == b for a, b in zip(same, cal.rig, strict=True))
    h = np.zeros(len(cal.param_names))
    h[cal.param_names.index("left.f")] = 2.0
    moved = perturbed_rig(cal, h)
    assert moved["left"].fx == pytest.approx(cal.rig["left"].fx + 2.0)
    assert moved["left"].fy / moved["left"].fx == pytest.approx(cal.rig["left"].fy / cal.rig["left"].fx)
    assert moved["right"] == cal.rig["right"]


def test_relative_orientation_depends_on_rng_only(scene, rng):
    rig = scene[0]
    obs = noisy_obs(scene, 0.05, rng)
    sizes = [c.size for c in rig]
    a = initial_rig(obs, sizes, 900.0, rng=3)
    b = initial_rig(obs, sizes, 900.0, rng=3)
    assert all(x == y for x, y in zip(a, b, strict=True))
    g1 = initial_rig(obs, sizes, 900.0, rng=np.random.default_rng(5))
    g2 = initial_rig(obs, sizes, 900.0, rng=np.random.default_rng(5))
    assert all(x == y for x, y in zip(g1, g2, strict=True))
    for cam, tru in zip(g1, rig, strict=True):  # any seed gives a usable start
        assert np.linalg.norm(cam.centre - (tru.centre - rig["center"].centre)) < 0.2


def test_observations_check_their_shapes(scene):
    from mocaplab.errors import ShapeError

    rig, _, xy = scene
    with pytest.raises(ShapeError, match="xy: expected shape"):
        BarObservations(xy[:2], 1.0, tuple(rig.names))
    dets = [[xy[c, p] for c in range(3)] for p in range(5)]
    dets[2][1] = xy[1, 2].ravel()
    with pytest.raises(ShapeError, match=r"detections\[2\]\[1\]"):
        bar_observations(dets, 1.0, rig.names)
    with pytest.raises(ShapeError, match=r"detections\[0\]: expected one array per camera"):
        bar_observations([dets[0][:2]], 1.0, rig.names)


def test_high_correlations_between_precise_parameters_need_no_action():
    params = {"left.f": {"value": 900.0, "std": 0.2}, "left.cy": {"value": 288.0, "std": 0.3},
              "left.rz": {"value": 0.01, "std": 1e-4}, "right.fx": {"value": 900.0, "std": 1.5},
              "right.cx": {"value": 384.0, "std": 0.7}, "right.p2": {"value": 1e-4, "std": 1e-5}}

    def corr(a, b):
        return f"high correlation +0.970 between {a} and {b}: the bar positions do not separate them well"

    other = "sigma0 = 4.10 (converged): the adjustment does not explain the observations"
    warnings = [corr("left.rz", "left.cy"), corr("left.f", "right.fx"), corr("right.cx", "right.p2"),
                corr("left.rz", "right.p2"), other]
    act, expected = correlation_warnings(warnings, params)
    # right.fx: 1.5 px is 0.17 % of 900 (> 0.1 %); right.cx: 0.7 px (> 0.5 px)
    assert act == [corr("left.f", "right.fx"), corr("right.cx", "right.p2"), other]
    assert expected == [corr("left.rz", "left.cy"), corr("left.rz", "right.p2")]
    # a parameter the report does not list is taken as precise; nothing is lost or doubled
    act, expected = correlation_warnings([corr("a.f", "b.cy")], {})
    assert (act, expected) == ([], [corr("a.f", "b.cy")])
