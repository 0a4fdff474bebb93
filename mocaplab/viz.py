"""Figure builders: matplotlib for images, plotly for 3-D views.

Every function returns a figure and shows nothing by itself.  Plotly figures
are plain ``go.Figure`` objects (they survive into offline HTML reports;
widgets do not).  Call :func:`setup_notebook` once per notebook so that
figures are embedded with their JavaScript when the notebook is exported.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .camera import Camera, Rig

__all__ = [
    "animation_figure",
    "bar_figure",
    "bone_polyline",
    "cloud_trace",
    "ellipsoid_trace",
    "mesh_trace",
    "residual_figure",
    "rig_traces",
    "scene_figure",
    "setup_notebook",
    "show_detections",
    "show_images",
    "skeleton_trace",
    "track_player",
    "trajectory_traces",
    "vector_field_trace",
]


def setup_notebook() -> None:
    """Plotly renderer that shows figures live and keeps them in exported HTML."""
    import plotly.io as pio

    pio.renderers.default = "plotly_mimetype+notebook"


def show_images(images: Sequence[np.ndarray], titles: Sequence[str] = (), *,
                points: Sequence[np.ndarray | None] | None = None, aspect: float = 1.0,
                width: float = 15.0, cmap: str = "gray", vmin=0, vmax=255):
    """Images side by side, optionally with points (N, 2) marked on each.

    ``aspect`` is the pixel height / width ratio (2.0 for a field of an
    interlaced frame, so the body keeps its proportions).
    """
    import matplotlib.pyplot as plt

    n = len(images)
    h, w = images[0].shape[:2]
    fig, axes = plt.subplots(1, n, figsize=(width, width / n * h * aspect / w + 0.6),
                             squeeze=False)
    for i, (ax, img) in enumerate(zip(axes[0], images, strict=True)):
        ax.imshow(img, cmap=cmap, vmin=vmin, vmax=vmax, aspect=aspect, interpolation="nearest")
        if i < len(titles):
            ax.set_title(titles[i])
        if points is not None and points[i] is not None and len(points[i]):
            p = np.asarray(points[i])
            ax.scatter(p[:, 0], p[:, 1], s=40, facecolors="none", edgecolors="#ff3030",
                       linewidths=1.5)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    return fig


def rig_traces(rig: Rig, *, scale: float = 0.3, color: str = "#1f77b4"):
    """Plotly traces drawing each camera as a small frustum with its name."""
    import plotly.graph_objects as go

    traces = []
    for cam in rig:
        traces += _frustum(cam, scale, color, go)
    return traces


def _frustum(cam: Camera, scale: float, color: str, go):
    w, h = cam.width, cam.height
    corners = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], dtype=np.float64)
    xn = np.stack([(corners[:, 0] - cam.cx) / cam.fx, (corners[:, 1] - cam.cy) / cam.fy], 1)
    rays = np.concatenate([xn, np.ones((4, 1))], 1) * scale
    world = rays @ cam.R + cam.centre
    c = cam.centre
    xs, ys, zs = [], [], []
    for i in range(4):
        for p in (c, world[i], world[(i + 1) % 4], c):
            xs.append(p[0])
            ys.append(p[1])
            zs.append(p[2])
        xs.append(None)
        ys.append(None)
        zs.append(None)
    return [
        go.Scatter3d(x=xs, y=ys, z=zs, mode="lines", line=dict(color=color, width=3),
                     name=cam.name, showlegend=False, hoverinfo="skip"),
        go.Scatter3d(x=[c[0]], y=[c[1]], z=[c[2]], mode="markers+text", text=[cam.name],
                     marker=dict(size=3, color=color), showlegend=False),
    ]


def mesh_trace(vertices: np.ndarray, faces: np.ndarray, *, intensity=None, color="#c8b49a",
               name: str = "mesh", max_faces: int = 60000, opacity: float = 1.0,
               colorscale: str = "Gray", showscale: bool = False):
    """A plotly Mesh3d of a triangle mesh (every k-th face kept beyond ``max_faces``: make
    coarser meshes for display rather than relying on it)."""
    import plotly.graph_objects as go

    f = np.asarray(faces, dtype=np.int32)
    if len(f) > max_faces:
        f = f[:: int(np.ceil(len(f) / max_faces))]
    vertices = np.asarray(vertices, dtype=np.float32)  # half the bytes in an HTML page
    if intensity is not None:
        intensity = np.asarray(intensity, dtype=np.float32)
    kw = (dict(intensity=intensity, colorscale=colorscale, showscale=showscale)
          if intensity is not None else dict(color=color))
    return go.Mesh3d(x=vertices[:, 0], y=vertices[:, 1], z=vertices[:, 2], i=f[:, 0], j=f[:, 1],
                     k=f[:, 2], name=name, flatshading=False, opacity=opacity,
                     lighting=dict(ambient=0.4, diffuse=0.8), hoverinfo="skip", **kw)


def cloud_trace(xyz: np.ndarray, *, color=None, size: float = 1.5, name: str = "points",
                max_points: int = 200_000, colorscale: str = "Viridis", rng=0):
    """A plotly point cloud, randomly thinned to ``max_points`` (float32 to keep HTML small)."""
    import plotly.graph_objects as go

    xyz = np.asarray(xyz)
    idx = np.arange(len(xyz))
    if len(xyz) > max_points:
        idx = np.sort(np.random.default_rng(rng).choice(len(xyz), max_points, replace=False))
    c = None if color is None else (np.asarray(color)[idx] if np.ndim(color) else color)
    p = xyz[idx].astype(np.float32)
    return go.Scatter3d(x=p[:, 0], y=p[:, 1], z=p[:, 2], mode="markers", name=name,
                        marker=dict(size=size, color=c, colorscale=colorscale), hoverinfo="skip")


def scene_figure(traces, *, title: str = "", height: int = 600, pad: float = 0.08):
    """A 3-D figure with equal axis scales, Z up, framed around everything it draws.

    The axis ranges reach ``pad`` times the largest extent beyond the
    traces' points on every side, so that nothing (a camera's name at the edge
    of the scene included) is cut off.
    """
    import plotly.graph_objects as go

    fig = go.Figure(traces)
    scene = dict(aspectmode="data", xaxis_title="x (m)", yaxis_title="y (m)",
                 zaxis_title="z (m)", camera=dict(up=dict(x=0, y=0, z=1)))
    box = _scene_box(fig)
    if box is not None:
        lo, hi = box
        margin = pad * float(np.max(hi - lo)) + 1e-3
        lo, hi = lo - margin, hi + margin
        scene.update(aspectmode="manual", aspectratio=dict(zip("xyz", ((hi - lo) / np.max(hi - lo)).tolist(),
                                                                strict=True)),
                     **{f"{a}axis": dict(range=[float(lo[i]), float(hi[i])], title=f"{a} (m)")
                        for i, a in enumerate("xyz")})
        scene.pop("xaxis_title"), scene.pop("yaxis_title"), scene.pop("zaxis_title")
    fig.update_layout(title=title, height=height, margin=dict(l=0, r=0, t=40 if title else 0, b=0),
                      scene=scene)
    return fig


def _scene_box(fig):
    """(low, high) corners (3,) of every 3-D trace's points, or None when there are none."""
    pts = []
    for tr in fig.data:
        xyz = [getattr(tr, a, None) for a in "xyz"]
        if any(v is None for v in xyz):
            continue
        try:
            arr = np.array([np.asarray(v, dtype=float) for v in xyz])
        except (TypeError, ValueError):
            continue
        if arr.ndim == 2 and arr.shape[1]:
            pts.append(arr.T[np.isfinite(arr.T).all(1)])
    pts = [p for p in pts if len(p)]
    if not pts:
        return None
    allp = np.concatenate(pts)
    return allp.min(0), allp.max(0)


def bar_figure(targets: np.ndarray, rig: Rig | None = None, *, title: str = "Bar positions"):
    """Plotly view of bar positions (P, 2, 3) as segments, with the cameras."""
    import plotly.graph_objects as go

    xs, ys, zs = [], [], []
    for a, b in targets:
        xs += [a[0], b[0], None]
        ys += [a[1], b[1], None]
        zs += [a[2], b[2], None]
    traces = [go.Scatter3d(x=xs, y=ys, z=zs, mode="lines+markers", name="bar",
                           line=dict(color="#d62728", width=2), marker=dict(size=2))]
    if rig is not None:
        traces += rig_traces(rig)
    return scene_figure(traces, title=title)


def show_detections(images, detections, titles=(), *, true_xy=None, vmax=120, width=15.0):
    """Bar images with target candidates: accepted (green circles), rejected (red crosses).

    ``detections`` holds one :class:`~mocaplab.calibration.Targets` per image;
    ``true_xy`` optionally one (K, 2) array of true positions per image (blue dots).
    """
    fig = show_images(images, titles, vmax=vmax, width=width)
    for i, (ax, t) in enumerate(zip(fig.axes, detections, strict=True)):
        ok = t.reason == 0
        ax.scatter(t.xy[ok, 0], t.xy[ok, 1], s=90, facecolors="none", edgecolors="#2ca02c",
                   linewidths=1.5, label="accepted")
        ax.scatter(t.xy[~ok, 0], t.xy[~ok, 1], s=60, marker="x", c="#d62728", label="rejected")
        if true_xy is not None:
            ax.scatter(true_xy[i][:, 0], true_xy[i][:, 1], s=6, c="#1f77b4", label="truth")
    fig.axes[0].legend(loc="lower left", fontsize=8)
    return fig


def residual_figure(xy, residuals, rig: Rig, *, scale: float = 2000.0, rejected=None):
    """Image residual vectors per camera, magnified ``scale`` times.

    ``xy`` and ``residuals`` are (C, P, 2, 2) as in :class:`~mocaplab.calibration.Calibration`.
    """
    import matplotlib.pyplot as plt

    C = len(rig)
    fig, axes = plt.subplots(1, C, figsize=(5 * C, 4.2), squeeze=False)
    for c, ax in enumerate(axes[0]):
        cam = rig[c]
        p = xy[c].reshape(-1, 2)
        r = residuals[c].reshape(-1, 2)
        ok = np.isfinite(r).all(1)
        ax.quiver(p[ok, 0], p[ok, 1], r[ok, 0] * scale, r[ok, 1] * scale, angles="xy",
                  scale_units="xy", scale=1, width=0.004, color="#1f77b4")
        if rejected is not None:
            bad = rejected[c].reshape(-1)
            ax.scatter(p[bad, 0], p[bad, 1], marker="x", c="#d62728", s=40, label="rejected")
        rms = np.sqrt(np.mean(np.sum(r[ok] ** 2, 1))) if ok.any() else np.nan
        ax.set_title(f"{cam.name}: RMS {rms:.4f} px (arrows x{scale:g})")
        ax.set_xlim(0, cam.width)
        ax.set_ylim(cam.height, 0)
        ax.set_aspect("equal")
    fig.tight_layout()
    return fig


def skeleton_trace(skeleton, theta, scales=None, *, color: str = "#d62728", name: str = "skeleton"):
    """The skeleton of a pose as one line trace: every bone from its joint to its end."""
    import plotly.graph_objects as go

    xyz = bone_polyline(skeleton, theta, scales)
    return go.Scatter3d(x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], mode="lines+markers", name=name,
                        line=dict(color=color, width=5), marker=dict(size=2.5, color=color),
                        hoverinfo="skip")


def bone_polyline(skeleton, theta, scales=None) -> np.ndarray:
    """Bones (joint to end) separated by NaN rows, float32, for line traces."""
    ends = skeleton.part_ends(theta, scales)
    gap = np.full((len(ends), 1, 3), np.nan)
    return np.concatenate([ends, gap], axis=1).reshape(-1, 3).astype(np.float32)


def _unit_sphere(n: int = 10):
    u, v = np.meshgrid(np.linspace(0, np.pi, n), np.linspace(0, 2 * np.pi, 2 * n, endpoint=False),
                       indexing="ij")
    P = np.stack([np.sin(u) * np.cos(v), np.sin(u) * np.sin(v), np.cos(u)], -1).reshape(-1, 3)
    m = 2 * n
    faces = [(i * m + j, i * m + (j + 1) % m, (i + 1) * m + j) for i in range(n - 1) for j in range(m)]
    faces += [(i * m + (j + 1) % m, (i + 1) * m + (j + 1) % m, (i + 1) * m + j)
              for i in range(n - 1) for j in range(m)]
    return P, np.array(faces)


def ellipsoid_trace(balls, part_transforms, *, level: float = 0.5, color: str = "#9ecae1",
                    opacity: float = 0.5, name: str = "metaballs"):
    """Every metaball as an ellipsoid, in one Mesh3d.

    Each is drawn where its own field ``w exp(-2 d)`` would equal ``level``
    with weight 1 (``d = ln(1 / level) / 2``: 0.59 L for 0.5), so that the
    primitives show their sizes side by side as in the paper's figure 16;
    the blended surface is the isosurface.
    """

    P, F = _unit_sphere()
    k = np.sqrt(np.log(1.0 / level) / 2.0)
    R, c = balls.world(part_transforms)
    V = np.einsum("mij,mnj->mni", R, k * P[None] * balls.radii[:, None, :]) + c[:, None]
    faces = (F[None] + len(P) * np.arange(len(balls))[:, None, None]).reshape(-1, 3)
    return mesh_trace(V.reshape(-1, 3), faces, color=color, name=name, opacity=opacity)


def animation_figure(skeleton, thetas, scales=None, *, skin=None, fps: float = 25.0,
                     title: str = "", height: int = 600):
    """A pose sequence with a frame slider and a play button (works in offline HTML).

    Parameters
    ----------
    skeleton : Skeleton
    thetas : array_like, shape (T, D)
    scales : array_like, shape (P,), optional
    skin : Skin, optional
        Posed per frame by linear blend skinning and shown as a mesh; keep it
        small (a few thousand vertices: every frame carries its vertices).
    """
    import plotly.graph_objects as go

    thetas = np.asarray(thetas, dtype=np.float64)
    transforms = skeleton.part_transforms(thetas, scales)

    def frame_traces(k):
        out = [skeleton_trace(skeleton, thetas[k], scales)]
        if skin is not None:
            V, _ = skin.posed(transforms[k])
            out.append(mesh_trace(V.astype(np.float32), skin.faces, name="skin", opacity=0.6))
        return out

    first = frame_traces(0)
    fig = scene_figure(first, title=title, height=height)
    ends = skeleton.part_ends(thetas, scales).reshape(-1, 3)
    lo, hi = ends.min(axis=0) - 0.2, ends.max(axis=0) + 0.2
    fig.frames = [go.Frame(data=frame_traces(k), name=str(k)) for k in range(len(thetas))]
    ms = 1000.0 / fps
    play = dict(label="play", method="animate",
                args=[None, dict(frame=dict(duration=ms, redraw=True), fromcurrent=True)])
    ratio = (hi - lo) / (hi - lo).max()
    fig.update_layout(
        scene=dict(aspectmode="manual", aspectratio=dict(x=ratio[0], y=ratio[1], z=ratio[2]),
                   **{f"{a}axis": dict(range=[lo[i], hi[i]], autorange=False)
                      for i, a in enumerate("xyz")}),
        updatemenus=[dict(type="buttons", showactive=False, buttons=[play], x=0.05, y=0.05)],
        sliders=[dict(active=0, currentvalue=dict(prefix="frame "), pad=dict(t=30),
                      steps=[dict(label=str(k), method="animate",
                                  args=[[str(k)], dict(mode="immediate",
                                                       frame=dict(duration=0, redraw=True))])
                             for k in range(len(thetas))])])
    return fig


def trajectory_traces(xyz, *, speed=None, max_tracks: int = 1500, name: str = "trajectories",
                      colorscale: str = "Turbo", cmax: float | None = None, rng=0):
    """Trajectories (T, N, 3) as one plotly line trace, coloured by speed (T, N) when given.

    Tracks are randomly thinned to ``max_tracks`` and separated by NaN breaks
    (where a point is not tracked the line is broken, too).
    """
    import plotly.graph_objects as go

    X = np.asarray(xyz, dtype=np.float64)
    idx = np.arange(X.shape[1])
    if len(idx) > max_tracks:
        idx = np.sort(np.random.default_rng(rng).choice(len(idx), max_tracks, replace=False))
    T = X.shape[0]
    pts = np.full((len(idx), T + 1, 3), np.nan)
    pts[:, :T] = X[:, idx].transpose(1, 0, 2)
    line = dict(width=3)
    if speed is not None:
        v = np.full((len(idx), T + 1), np.nan)
        v[:, :T] = np.asarray(speed)[:, idx].T
        c = v.reshape(-1)
        line.update(color=np.nan_to_num(c, nan=0.0).astype(np.float32), colorscale=colorscale,
                    cmin=0.0, cmax=cmax if cmax is not None else float(np.nanpercentile(c, 99)),
                    colorbar=dict(title="m/s"))
    p = pts.reshape(-1, 3).astype(np.float32)
    return go.Scatter3d(x=p[:, 0], y=p[:, 1], z=p[:, 2], mode="lines", line=line, name=name,
                        hoverinfo="skip")


def vector_field_trace(xyz, velocity, *, scale: float = 0.04, color: str = "#1f77b4",
                       name: str = "velocity", max_vectors: int = 2000, rng=0):
    """Velocities (N, 3) drawn as short segments from the points (N, 3), ``scale`` seconds long."""
    import plotly.graph_objects as go

    P = np.asarray(xyz, dtype=np.float64)
    V = np.asarray(velocity, dtype=np.float64)
    ok = np.nonzero(np.isfinite(P).all(1) & np.isfinite(V).all(1))[0]
    if len(ok) > max_vectors:
        ok = np.sort(np.random.default_rng(rng).choice(ok, max_vectors, replace=False))
    seg = np.full((len(ok), 3, 3), np.nan)
    seg[:, 0] = P[ok]
    seg[:, 1] = P[ok] + scale * V[ok]
    p = seg.reshape(-1, 3).astype(np.float32)
    return go.Scatter3d(x=p[:, 0], y=p[:, 1], z=p[:, 2], mode="lines", name=name,
                        line=dict(color=color, width=2), hoverinfo="skip")


def track_player(images, xy, *, aspect: float = 1.0, title: str = "", color=None,
                 max_points: int = 3000, height: int = 520, rng=0):
    """One camera's images (T, H, W) with its tracked points (T, N, 2) and a frame slider.

    Works in offline HTML: each frame carries its image as an embedded PNG and
    its points.  ``aspect`` stretches the rows (2 for fields of interlaced video).
    """
    import base64

    import cv2
    import plotly.graph_objects as go

    from .dataset import encode_png

    imgs = np.asarray(images)
    P = np.asarray(xy, dtype=np.float64)
    T, H, W = imgs.shape
    idx = np.arange(P.shape[1])
    if len(idx) > max_points:
        idx = np.sort(np.random.default_rng(rng).choice(len(idx), max_points, replace=False))
    Hs = int(round(H * aspect))
    c = None if color is None else np.asarray(color)[idx]

    def traces(k):
        im = cv2.resize(imgs[k], (W, Hs), interpolation=cv2.INTER_NEAREST) if Hs != H else imgs[k]
        src = "data:image/png;base64," + base64.b64encode(encode_png(im)).decode()
        pts = P[k, idx]
        return [go.Image(source=src, hoverinfo="skip"),
                go.Scatter(x=pts[:, 0], y=(pts[:, 1] + 0.5) * aspect - 0.5, mode="markers",
                           marker=dict(size=3, color=c if c is not None else "#ff7f0e",
                                       colorscale="Turbo"), hoverinfo="skip", name="tracked")]

    fig = go.Figure(traces(0))
    fig.frames = [go.Frame(data=traces(k), name=str(k)) for k in range(T)]
    fig.update_layout(
        title=title, height=height, margin=dict(l=10, r=10, t=40 if title else 10, b=10),
        xaxis=dict(range=[-0.5, W - 0.5], visible=False),
        yaxis=dict(range=[Hs - 0.5, -0.5], visible=False, scaleanchor="x"),
        updatemenus=[dict(type="buttons", showactive=False, x=0.05, y=-0.02, buttons=[dict(
            label="play", method="animate",
            args=[None, dict(frame=dict(duration=120, redraw=True), fromcurrent=True)])])],
        sliders=[dict(active=0, currentvalue=dict(prefix="frame "), pad=dict(t=30),
                      steps=[dict(label=str(k), method="animate",
                                  args=[[str(k)], dict(mode="immediate",
                                                       frame=dict(duration=0, redraw=True))])
                             for k in range(T)])])
    return fig
