"""Benchmark of the body model (section 3): its kernels' speed and its fidelity to the studio's body.

The default model is posed at the studio's true states and limb lengths of
frame 0 (no fitting) and its surfaces (per-part isosurfaces, the global
isosurface, the layered skin) are compared with the studio's mesh both ways.
"""

from __future__ import annotations

import os
from functools import partial

import numpy as np

from data_synth import StudioTruth

from ..body.mesh import isosurface
from ..body.model import default_model
from ..body.skin import chains, layered_skin
from ..dataset import Dataset
from ..evaluate import distance_summary, point_mesh_distance
from .data import default_dataset
from .figures import Figure
from .timing import best_time

__all__ = ["bench_body", "both_ways"]


def both_ways(truth: StudioTruth, vertices, faces, frame: int = 0, column: int = 0
              ) -> tuple[float, float, float]:
    """Mean studio-to-surface and surface-to-studio distances and the p90 of both, mm, for the
    studio's body at ``frame`` (time ``column`` of its fields)."""
    to_surface = point_mesh_distance(truth.posed_vertices(frame, column), vertices, faces)
    to_studio = truth.distance_to_mesh(vertices, frame, column)
    both = distance_summary(np.concatenate([to_surface, to_studio]))
    return (1000 * distance_summary(to_surface).mean, 1000 * distance_summary(to_studio).mean,
            1000 * both.p90)


def bench_body(dataset: Dataset | None) -> list[Figure]:
    """The body model's kernels and surfaces, and its fidelity to the studio's body."""
    model = default_model()
    sk = model.skeleton
    ds = dataset or default_dataset(progress=False)
    truth = StudioTruth.load(ds)
    theta, scales = truth.states[0, 0], truth.scales
    balls, T = model.metaballs(scales), model.part_transforms(theta, scales)
    rng = np.random.default_rng(0)
    lo, hi = T[:, :3, 3].min(axis=0) - 0.15, T[:, :3, 3].max(axis=0) + 0.15
    X = rng.uniform(lo, hi, (100_000, 3))
    t_field, _ = best_time(model.field, X, theta, scales, warm_up=True)
    t_jac, _ = best_time(model.field_jacobian, X, theta, scales, warm_up=True)
    per_part = [[p] for p in range(len(sk.parts))]
    t_iso, iso = best_time(isosurface, balls, T, model.threshold, warm_up=True)
    t_iso_part, iso_part = best_time(partial(isosurface, groups=per_part), balls, T,
                                     model.threshold, warm_up=True)
    t_skin, skin = best_time(layered_skin, model, theta, scales, warm_up=True)
    fid = {name: both_ways(truth, m.vertices, m.faces) for name, m in
           (("part", iso_part), ("global", iso), ("skin", skin))}
    note_fid = ("frame 0 of the studio walk, the default model at the true states and limb "
                "lengths, no fitting; mean of studio-to-model and model-to-studio distances")
    n_chain = len(chains(sk))
    return [
        Figure("field_s", t_field, "s", note=f"100,000 points, {len(model)} primitives, "
               f"{os.cpu_count()} threads"),
        Figure("field_with_jacobian_s", t_jac, "s", "<= 0.2",
               note=f"field, pose Jacobian (N x {sk.n_dofs}) and radius derivatives (N x "
                    f"{len(model)} x 3)"),
        Figure("isosurface_5mm_s", t_iso, "s", "<= 1",
               note=f"global field (eq. 4), {len(iso.vertices)} vertices"),
        Figure("isosurface_parts_5mm_s", t_iso_part, "s", "<= 1",
               note=f"union of the {len(sk.parts)} per-part surfaces (the fitting's eq. 15), "
                    f"{len(iso_part.vertices)} vertices"),
        Figure("layered_skin_s", t_skin, "s", "<= 2",
               note=f"{skin.n_vertices} vertices, {len(skin.faces)} triangles, {n_chain} chains"),
        Figure("model_to_studio_mean_distance_mm", float(np.mean(fid["part"][:2])), "mm",
               note=note_fid + f"; per-part surfaces: studio-to-model {fid['part'][0]:.1f}, "
                    f"model-to-studio {fid['part'][1]:.1f}, p90 {fid['part'][2]:.1f}"),
        Figure("global_isosurface_to_studio_mean_distance_mm", float(np.mean(fid["global"][:2])),
               "mm", note=f"studio-to-model {fid['global'][0]:.1f}, model-to-studio "
                          f"{fid['global'][1]:.1f}, p90 {fid['global'][2]:.1f}"),
        Figure("skin_to_studio_mean_distance_mm", float(np.mean(fid["skin"][:2])), "mm",
               note=f"studio-to-skin {fid['skin'][0]:.1f}, skin-to-studio {fid['skin'][1]:.1f} "
                    f"(a limb's cap inside the trunk counts), p90 {fid['skin'][2]:.1f}"),
    ]
