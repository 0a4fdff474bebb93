"""Benchmark of the body-model fitting (section 4) against the studio's true skeleton and body.

The stages run on an in-memory copy of the dataset with the true rig: the
surface of the clicked frame, its tracking with new points every tenth frame
(``run_surface``, ``run_tracking`` with their defaults); the clicks are the
studio's simulated ones (``clicks.json``: true joints with 3 cm of noise),
and :func:`~mocaplab.fitting.sequence.fit_sequence` fits the default model.
Truth: the studio's joints (the parts' proximal ends), limb lengths, joint
angles and mesh.  Baselines in the same run: the clicked joints tracked as
key points and triangulated (a skeleton without a body model), and the fit of
the body in the clicked frame with skeleton and primitives alternating
against all at once.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from data_synth import StudioTruth

from ..body.mesh import isosurface
from ..body.model import default_model
from ..camera import default_template
from ..dataset import Dataset, MemoryDataset
from ..engine import open_executor
from ..fitting import fit
from ..fitting.initial import clicks_from_dict, initial_posture
from ..fitting.sequence import SequenceConfig, fit_sequence, frame_observations, upright_inputs
from ..stages import (
    DatasetFrames,
    DatasetMasks,
    SurfaceStageConfig,
    TrackingStageConfig,
    run_surface,
    run_tracking,
)
from ..tracking import TrackingConfig, Trajectories, track
from .body import both_ways
from .data import default_dataset
from .figures import Figure

__all__ = ["bench_fit", "joint_errors"]

SAGITTAL = ("hip_l_flex", "hip_r_flex", "knee_l_flex", "knee_r_flex", "elbow_l_flex",
            "elbow_r_flex")


def joint_errors(model, thetas, scales, truth_joints, parts, world_from_fit=None) -> np.ndarray:
    """Distances (F, K) between the model's and the true joints of ``parts``, metres.

    ``world_from_fit`` (3, 3) turns the model's frame into the truth's
    (``SequenceFit.world_from_fit``).
    """
    sk = model.skeleton
    nodes = [sk.parts[sk.part_index(p)].node for p in parts]
    J = sk.joint_positions(np.asarray(thetas), scales)[:, nodes]
    if world_from_fit is not None:
        J = J @ np.asarray(world_from_fit).T
    return np.linalg.norm(J - truth_joints[:, nodes], axis=-1)


def _surface_distance(model, state, truth, k: int, column: int, world_from_fit=None) -> float:
    """Mean of studio-to-model and model-to-studio distances of frame k, mm."""
    T = model.part_transforms(state.theta[k], state.scales)
    balls = model.metaballs(state.scales, state.shape, state.model_radii(model))
    iso = isosurface(balls, T, model.threshold, groups=[[p] for p in range(len(T))])
    V = iso.vertices if world_from_fit is None else iso.vertices @ np.asarray(world_from_fit).T
    return float(np.mean(both_ways(truth, V, iso.faces, k, column)[:2]))


def bench_fit(dataset: Dataset | None) -> list[Figure]:
    """Fit the default model to the tracked studio walk from the simulated clicks."""
    ds = dataset if dataset is not None else default_dataset(progress=False)
    truth = StudioTruth.load(ds)
    meta = truth.meta
    column = truth.time_index(meta.parity)
    rig = ds.load_field_rig(truth.rig)
    tpl = default_template(len(rig))
    model = default_model()
    sk = model.skeleton
    clicks = clicks_from_dict(ds.load_json("clicks.json"), list(rig.names))
    k0 = clicks.frame
    T = meta.frame_count
    twin = MemoryDataset.from_dataset(ds)
    twin.save_rig(truth.rig)
    with open_executor("processes", workers=2) as pool:
        run_surface(twin, SurfaceStageConfig(frames=(k0,)))
        track_report = run_tracking(twin, TrackingStageConfig(start=k0), executor=pool)
        kept = Trajectories.from_arrays(twin.load_result("tracking", "filtered"))
        keys = track(DatasetFrames(twin), rig, clicks.xy, template=tpl, start=k0, stop=T,
                     fps=meta.fps,
                     config=TrackingConfig())
        masks, images = DatasetMasks(twin), DatasetFrames(twin)
        t0 = time.perf_counter()
        seq = fit_sequence(model, list(rig), kept, clicks, SequenceConfig(), masks=masks,
                           images=images, executor=pool)
        t_seq = time.perf_counter() - t0
        # the same fit without the silhouettes, and without the re-acquisition
        variants = {
            "no_silhouettes": fit_sequence(model, list(rig), kept, clicks, SequenceConfig(),
                                           images=images, executor=pool),
            "no_reacquisition": fit_sequence(model, list(rig), kept, clicks,
                                             replace(SequenceConfig(), reacquire=None),
                                             masks=masks, executor=pool),
            "no_functional": fit_sequence(model, list(rig), kept, clicks,
                                          replace(SequenceConfig(), functional=None),
                                          masks=masks, images=images, executor=pool),
            "no_hidden": fit_sequence(model, list(rig), kept, clicks,
                                      replace(SequenceConfig(), hidden_sigma=None),
                                      masks=masks, images=images, executor=pool)}
    true_joints = truth.joints[:, column]                       # (T, D, 3)
    true_theta = truth.states[:, column]
    parts = sk.part_names
    R = seq.world_from_fit
    err = joint_errors(model, seq.state.theta, seq.state.scales, true_joints, parts, R)
    per_part = 1000 * err.mean(axis=0)
    arms = {side: float(1000 * err[:, [parts.index(f"{p}_{side}") for p in
                                       ("upper_arm", "forearm", "hand")]].mean())
            for side in ("l", "r")}
    worst_arm = max(arms, key=arms.get)
    click_parts = list(clicks.parts)
    err_fit_clicked = joint_errors(model, seq.state.theta, seq.state.scales, true_joints,
                                   click_parts, R)
    # baseline: the clicked joints tracked and triangulated, no body model
    nodes = [sk.parts[sk.part_index(p)].node for p in click_parts]
    kerr = np.linalg.norm(keys.xyz - true_joints[:, nodes], axis=-1)
    k_fin = np.isfinite(kerr)
    init_err = joint_errors(model, seq.initial.theta, seq.initial.scales,
                            true_joints[k0:k0 + 1], parts, R)
    lengths = sk.bone_lengths(seq.state.scales)
    true_lengths = sk.bone_lengths(truth.scales)
    len_err = 1000 * np.abs(lengths - true_lengths)
    sag = [sk.dof_index(n) for n in SAGITTAL]
    ang = np.rad2deg(np.abs(seq.state.theta[:, sag] - true_theta[:, sag]))
    shape_after = _surface_distance(model, seq.state, truth, k0, column, R)
    true_state = seq.state.with_theta(true_theta)
    default_body = replace(true_state, scales=truth.scales, shape=model.unit_shape(),
                           radii=np.ones((len(model), 3)))
    shape_before = _surface_distance(model, default_body, truth, k0, column)
    # alternation against joint optimisation, the clicked frame's body fit
    _, _, kept_fit, j2, j3 = upright_inputs(list(rig), kept, clicks,
                                            SequenceConfig().click_sigma_px)
    init = initial_posture(model, j3, clicks=j2)
    obs0 = frame_observations(kept_fit, k0 - int(kept.frames[0]), clicks=j2)
    compare = {}
    for name, alternate in (("alternating", True), ("joint", False)):
        t1 = time.perf_counter()
        res = fit(model, [obs0], init, replace(SequenceConfig().body, alternate=alternate))
        e = joint_errors(model, res.state.theta, res.state.scales, true_joints[k0:k0 + 1], parts,
                         R)
        compare[name] = (float(1000 * e.mean()), time.perf_counter() - t1, res.cost[-1])
    per_frame_s = float(np.mean([f["seconds"] for f in seq.per_frame]))

    arm_cols = [parts.index(f"{p}_{worst_arm}") for p in ("upper_arm", "forearm", "hand")]
    arm_name = "left" if worst_arm == "l" else "right"

    def variant(v):
        e = joint_errors(model, v.state.theta, v.state.scales, true_joints, parts, v.world_from_fit)
        return float(1000 * e.mean()), float(1000 * e[:, arm_cols].mean())

    def arm_note(without: float, it: str) -> str:
        return f"the {arm_name} arm {arms[worst_arm]:.1f} mm with {it}, {without:.1f} mm without"

    no_sil, no_req = variant(variants["no_silhouettes"]), variant(variants["no_reacquisition"])
    n_sil = int(np.mean([f.get("silhouettes", 0) for f in seq.per_frame]))
    n_req = int(seq.reacquired.sum()) if seq.reacquired is not None else 0
    worst = int(np.argmax(per_part))
    nof = variants["no_functional"]
    functional = ", ".join(
        f"{name} ({v['frames']} frames, sigmas {'/'.join(f'{x:.0f}' for x in v['sigma_mm'])} mm, "
        f"moved {v['moved_mm']:.0f} mm{'' if v['used'] else ', not used'})"
        for name, v in seq.functional.items()) or "none"
    nof_err = joint_errors(model, nof.state.theta, nof.state.scales, true_joints, parts,
                           nof.world_from_fit)
    nof_len = 1000 * np.abs(sk.bone_lengths(nof.state.scales) - true_lengths)
    knees = [parts.index(f"shank_{s}") for s in "lr"]
    no_hid = variant(variants["no_hidden"])
    part_note = ", ".join(f"{p} {v:.0f}" for p, v in zip(parts, per_part, strict=True))
    return [
        Figure("frames", T, "", note=f"{T} frames; the stages' surface of frame {k0} and its "
                                     f"tracking ({track_report['points']} trajectories with the new "
                                     f"points, {int(kept.tracked.any(0).sum())} kept by the filters, "
                                     f"{int(np.isfinite(kept.xyz[-1, :, 0]).sum())} in the last "
                                     f"frame); clicks in frame {k0}; the true rig"),
        Figure("mpjpe_mm", float(1000 * err.mean()), "mm", "<= 15",
               peer={"name": "tracked key points, triangulated (no model)",
                     "value": float(1000 * kerr[k_fin].mean()) if k_fin.any() else None},
               note=f"mean 3-D error of the {len(parts)} joints (the parts' proximal ends) over "
                    f"all frames; per part: {part_note}; the peer is scored on the "
                    f"{len(click_parts)} clicked joints where tracked ({100 * k_fin.mean():.0f} % of "
                    f"them), where the fit's is {1000 * err_fit_clicked.mean():.1f} mm"),
        Figure("worst_part_mpjpe_mm", float(per_part[worst]), "mm",
               note=f"{parts[worst]}"),
        Figure("occluded_arm_mpjpe_mm", arms[worst_arm], "mm", "<= 25",
               note=f"the worse arm ({arm_name}; shoulder, elbow, "
                    f"wrist); the other {arms['r' if worst_arm == 'l' else 'l']:.1f} mm"),
        Figure("initial_mpjpe_mm", float(1000 * init_err.mean()), "mm",
               note=f"frame {k0}: the posture from the clicks alone (inverse kinematics), "
                    "before any fit"),
        Figure("limb_length_mae_mm", float(len_err.mean()), "mm", "<= 5",
               note="bone lengths of the 17 parts against the studio's; worst "
                    f"{parts[int(np.argmax(len_err))]} {len_err.max():.1f} mm"),
        Figure("shape_mean_distance_mm", shape_after, "mm", "<= 5",
               peer={"name": "default model at the true pose and lengths", "value": shape_before},
               note=f"frame {k0}: mean of fitted-model-to-studio and studio-to-model distances "
                    "(per-part surfaces, eq. 15)"),
        Figure("sagittal_angle_mae_deg", float(ang.mean()), "deg", "<= 3",
               note="hips, knees, elbows flexion over all frames; per DoF " +
                    ", ".join(f"{n} {v:.1f}" for n, v in zip(SAGITTAL, ang.mean(0), strict=True))),
        Figure("seconds_per_frame", per_frame_s, "s", "<= 1",
               note="one frame's motion fit (two passes: fit and smoothing; the mean of the "
                    "second), in a worker of 2"),
        Figure("sequence_seconds", t_seq, "s",
               note="clicks to the whole sequence's fit (initial posture, body, every frame "
                    "twice), 2 worker processes"),
        Figure("silhouettes_mpjpe_mm", float(1000 * err.mean()), "mm",
               peer={"name": "without silhouettes", "value": no_sil[0]},
               note=f"{n_sil} outline rays per frame on average (and every primitive inside the "
                    f"masks); {arm_note(no_sil[1], 'them')}"),
        Figure("reacquisition_mpjpe_mm", float(1000 * err.mean()), "mm",
               peer={"name": "without re-acquisition", "value": no_req[0]},
               note=f"{n_req} lost points re-acquired by the matcher where the fitted model "
                    f"predicted them; {arm_note(no_req[1], 'them')}"),
        Figure("functional_joints_mpjpe_mm", float(1000 * err.mean()), "mm",
               peer={"name": "without them", "value": float(1000 * nof_err.mean())},
               note=f"joint centres from the tracked parts' motion (the default; {functional}); "
                    f"knees {1000 * err[:, knees].mean():.1f} mm with them, "
                    f"{1000 * nof_err[:, knees].mean():.1f} without; limb lengths "
                    f"{len_err.mean():.1f} / {nof_len.mean():.1f} mm off; the worse arm "
                    f"{arms[worst_arm]:.1f} / {1000 * nof_err[:, arm_cols].mean():.1f} mm"),
        Figure("hidden_limbs_mpjpe_mm", float(1000 * err.mean()), "mm",
               peer={"name": "without the hidden limbs' gap filling", "value": no_hid[0]},
               note=f"DoFs whose parts drew fewer than {SequenceConfig().hidden_points} "
                    f"observations held and interpolated across the gap "
                    f"({int(seq.hidden.sum())} DoF-frames); {arm_note(no_hid[1], 'it')}"),
        Figure("alternating_mpjpe_mm", compare["alternating"][0], "mm",
               peer={"name": "all groups at once", "value": compare["joint"][0]},
               note=f"frame {k0}'s body fit from the clicks: alternating {compare['alternating'][1]:.1f} s "
                    f"cost {compare['alternating'][2]:.0f}; at once {compare['joint'][1]:.1f} s cost "
                    f"{compare['joint'][2]:.0f}"),
    ]
