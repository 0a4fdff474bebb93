"""Draw the README's picture, ``docs/overview.png``, from the synthetic studio.

Three panels of frame 0 of the small studio walk: the center camera's field with the fitted
body model's outline and skeleton projected into it (the paper's Fig. 17), the dense surface
measured by least squares matching (section 2.2, Fig. 5) and the fitted model's layered skin
(section 3.1) with its skeleton, both in the studio's world frame (Z up, ground at z = 0).

Run from the repository's root::

    python docs/make_figure.py            # writes docs/overview.png

It works on the notebooks' working copy of the small studio
(``data_synth.notebook_dataset(quick=True)``, under ``$MOCAPLAB_CACHE``, default
``~/.cache/mocaplab``): the stages' saved results there are reused when they are up to date
(as after ``pytest`` has run the notebooks; the picture then takes a few seconds), and
otherwise computed once, serially (the small studio's fit alone takes about three minutes
on two cores). The same inputs give the same PNG byte for byte.
"""

from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parent / "overview.png"


def fitted_results(ds):
    """Run (or reuse) the four stages on the small studio as its notebooks do."""
    from mocaplab.stages import (
        FittingStageConfig,
        SurfaceStageConfig,
        TrackingStageConfig,
        run_calibration,
        run_fitting,
        run_surface,
        run_tracking,
    )
    from mocaplab.surface import half_size_config

    run_calibration(ds)
    run_surface(ds, SurfaceStageConfig(frames=(0,), matching=half_size_config()))
    run_tracking(ds, TrackingStageConfig(new_every=None))
    run_fitting(ds, FittingStageConfig())


def draw(ds, out: Path = OUT, *, frame: int = 0) -> Path:
    """Write the three-panel PNG of ``frame`` of a fitted studio dataset ``ds`` to ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    from data_synth import StudioTruth
    from mocaplab.body.model import default_model
    from mocaplab.body.skin import layered_skin
    from mocaplab.fitting import BodyState
    from mocaplab.surface import Cloud
    from mocaplab.viz import bone_polyline

    meta = ds.load_meta()
    rig = ds.load_field_rig()
    centre = StudioTruth.load(ds).rig[meta.cameras[1]]

    def world(x):                     # the calibrated rig's frame (the center camera's) to the studio's
        return (np.asarray(x) - centre.t) @ centre.R

    surface = ds.load_result("surface", f"frame{frame:06d}")
    cloud = Cloud.from_arrays(surface)
    saved = ds.load_result("fitting", "motion")
    st = BodyState.from_arrays(saved)
    W = np.asarray(saved["world_from_fit"])           # the fit's frame to the rig's
    model = default_model()
    sk = model.skeleton
    skin = layered_skin(model, st.theta[frame], st.scales, st.shape, radii=st.model_radii(model),
                        around=16, subdivisions=1)
    verts = np.asarray(skin.vertices) @ W.T          # in the rig's frame
    bones = bone_polyline(sk, st.theta[frame], st.scales) @ W.T

    fig = Figure(figsize=(12, 4.2))
    ax = fig.add_subplot(1, 3, 1)
    img = ds.field(meta.cameras[1], frame) if meta.interlaced else ds.frame(meta.cameras[1], frame)
    ax.imshow(img, cmap="gray", aspect=2.0 if meta.interlaced else 1.0)
    xy = rig[1].project(verts)
    ax.plot(xy[:, 0], xy[:, 1], ",", color="#2ca02c", alpha=0.5)
    b = rig[1].project(bones)
    ax.plot(b[:, 0], b[:, 1], "-", color="#d62728", lw=1.2)
    rows, cols = np.nonzero(surface["mask"])        # the person's pixels, from background subtraction
    pad = 12
    ax.set_xlim(max(cols.min() - 4 * pad, 0), min(cols.max() + 4 * pad, img.shape[1]))
    ax.set_ylim(min(rows.max() + pad, img.shape[0]), max(rows.min() - pad, 0))
    ax.set_title(f"center camera, frame {frame}, with the fitted model", fontsize=9)
    ax.axis("off")

    ax = fig.add_subplot(1, 3, 2, projection="3d")
    p = world(cloud.xyz)
    ax.scatter(p[:, 0], p[:, 1], p[:, 2], s=1.2, c=cloud.grey, cmap="gray", vmin=0, vmax=255,
               depthshade=False)
    ax.set_title(f"measured surface: {len(cloud):,} points", fontsize=9)

    ax3 = fig.add_subplot(1, 3, 3, projection="3d")
    v = world(verts)
    ax3.plot_trisurf(v[:, 0], v[:, 1], v[:, 2], triangles=np.asarray(skin.faces),
                     color="#c8b49a", linewidth=0, antialiased=False, shade=True)
    line = world(bones)
    ax3.plot(line[:, 0], line[:, 1], line[:, 2], "-", color="#d62728", lw=1.2)
    ax3.set_title("fitted body model (layered skin)", fontsize=9)

    lo, hi = np.nanmin(v, axis=0), np.nanmax(v, axis=0)
    mid, half = (lo + hi) / 2, (hi - lo).max() / 2 * 1.05
    for a in (ax, ax3):
        a.set_xlim(mid[0] - half, mid[0] + half)
        a.set_ylim(mid[1] - half, mid[1] + half)
        a.set_zlim(mid[2] - half, mid[2] + half)
        a.set_box_aspect((1, 1, 1), zoom=1.45)
        a.view_init(elev=8, azim=-60)
        a.set_axis_off()
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.01, top=0.93, wspace=0.02)
    fig.savefig(out, dpi=80, metadata={"Software": None})
    return out


def main() -> None:
    from data_synth import notebook_dataset

    ds = notebook_dataset(quick=True)
    fitted_results(ds)
    print(draw(ds))


if __name__ == "__main__":
    main()
