"""Clicks a person makes: seed points in the camera images.

The picking logic lives in :class:`SeedPicker`, a plain Python object (which
camera, which point, LSM refinement, undo); :class:`SeedPickerWidget` is a
thin adapter that draws the images with matplotlib and forwards clicks.  In
JupyterLab use ``%matplotlib widget`` (ipympl) before creating it; clicks made
while a toolbar tool (zoom, pan) is active are ignored.  Everything a click
does can be done from Python with :meth:`SeedPicker.click`.
"""

from __future__ import annotations

import numpy as np

from .camera import Rig
from .surface import Seeds, SurfaceConfig, refine_seeds

__all__ = ["SeedPicker", "SeedPickerWidget"]


class SeedPicker:
    """Seed approximations clicked in C images, refined by least squares matching.

    The k-th click in each camera belongs to seed k.  As soon as every camera
    has its k-th click, the seed is refined (the template position is kept,
    the others are matched to it by LSM, constrained to the epipolar lines
    when a rig is given).

    Parameters
    ----------
    images : sequence of C images (H, W)
    rig : Rig, optional
        Cameras in the images' coordinates (for the epipolar constraint).
    template : int, optional
        The template camera (default the middle one).
    """

    def __init__(self, images, rig: Rig | None = None, *, template: int | None = None,
                 config: SurfaceConfig | None = None):
        self.images = [np.asarray(im) for im in images]
        self.rig = rig
        self.template = len(self.images) // 2 if template is None else template
        self.config = config or SurfaceConfig()
        self.clicks: list[list[tuple[float, float]]] = [[] for _ in self.images]
        self.refined: dict[int, np.ndarray] = {}  # seed -> (C, 2), NaN where not matched
        self.history: list[int] = []

    @property
    def n_cameras(self) -> int:
        return len(self.images)

    def click(self, camera: int, x: float, y: float) -> int:
        """Add the next click of ``camera``; returns the seed index it belongs to."""
        if not 0 <= camera < self.n_cameras:
            raise ValueError(f"camera: expected 0..{self.n_cameras - 1}, got {camera}")
        self.clicks[camera].append((float(x), float(y)))
        self.history.append(camera)
        k = len(self.clicks[camera]) - 1
        if all(len(c) > k for c in self.clicks):
            self._refine(k)
        return k

    def undo(self) -> None:
        """Remove the last click (and its seed's refinement)."""
        if not self.history:
            return
        camera = self.history.pop()
        k = len(self.clicks[camera]) - 1
        self.clicks[camera].pop()
        self.refined.pop(k, None)

    def _refine(self, k: int) -> None:
        t = np.array([self.clicks[self.template][k]])
        others = [c for c in range(self.n_cameras) if c != self.template]
        approx = np.array([[self.clicks[c][k]] for c in others])
        seeds, _ = refine_seeds(self.images, self.rig, t, approx, template=self.template,
                                config=self.config)
        out = np.full((self.n_cameras, 2), np.nan)
        out[self.template] = t[0]
        for j, c in enumerate(others):
            out[c] = seeds.search[j, 0]
        self.refined[k] = out

    def seeds(self) -> Seeds:
        """The seeds matched in every camera, ready for :func:`mocaplab.surface.measure`."""
        ks = [k for k, v in sorted(self.refined.items()) if np.isfinite(v).all()]
        others = [c for c in range(self.n_cameras) if c != self.template]
        if not ks:
            return Seeds(np.zeros((0, 2)), np.zeros((len(others), 0, 2)))
        arr = np.stack([self.refined[k] for k in ks], axis=1)  # (C, K, 2)
        return Seeds(arr[self.template], arr[others])


class SeedPickerWidget:
    """The three (or C) images side by side; a click in one places a seed's approximation.

    Red crosses are clicks, green circles the LSM-refined positions.  The
    underlying :class:`SeedPicker` is ``self.picker``; ``self.output`` is an
    ``ipywidgets.Output`` that shows messages and errors (``print`` in a
    callback shows nowhere).
    """

    def __init__(self, picker: SeedPicker, *, titles=None, aspect: float = 1.0,
                 width: float = 14.0):
        import matplotlib.pyplot as plt

        self.picker = picker
        try:
            import ipywidgets

            self.output = ipywidgets.Output()
        except ImportError:  # outside Jupyter the adapter still works
            self.output = None
        C = picker.n_cameras
        h, w = picker.images[0].shape
        with plt.ioff():  # shown once, by show(), not also by pyplot's automatic display
            self.fig, axes = plt.subplots(1, C, figsize=(width, width / C * h * aspect / w + 0.5))
        self.axes = list(np.atleast_1d(axes))
        titles = titles or [f"camera {c}" for c in range(C)]
        for ax, img, title in zip(self.axes, picker.images, titles, strict=True):
            ax.imshow(img, cmap="gray", vmin=0, vmax=255, aspect=aspect)
            ax.set_title(title)
            ax.set_xticks([])
            ax.set_yticks([])
        self._artists = []
        self.fig.tight_layout()
        self._cid = self.fig.canvas.mpl_connect("button_press_event", self._on_click)

    def _on_click(self, event) -> None:
        toolbar = getattr(self.fig.canvas, "toolbar", None)
        if toolbar is not None and getattr(toolbar, "mode", "") not in ("", None):
            return
        if event.inaxes not in self.axes or event.xdata is None:
            return
        try:
            self.picker.click(self.axes.index(event.inaxes), event.xdata, event.ydata)
            self.redraw()
        except Exception as e:  # shown to the person, not lost in a callback
            if self.output is not None:
                with self.output:
                    print(f"click failed: {e}")
            else:
                raise

    def click(self, camera: int, x: float, y: float) -> None:
        """Drive the widget from Python: the same as a click at (x, y) in ``camera``."""
        self.picker.click(camera, x, y)
        self.redraw()

    def redraw(self) -> None:
        for a in self._artists:
            a.remove()
        self._artists = []
        for c, ax in enumerate(self.axes):
            pts = np.array(self.picker.clicks[c]).reshape(-1, 2)
            if len(pts):
                self._artists.append(ax.scatter(pts[:, 0], pts[:, 1], marker="x", c="#d62728",
                                                s=50))
            ref = np.array([v[c] for v in self.picker.refined.values()]).reshape(-1, 2)
            ref = ref[np.isfinite(ref).all(1)]
            if len(ref):
                self._artists.append(ax.scatter(ref[:, 0], ref[:, 1], s=120, facecolors="none",
                                                edgecolors="#2ca02c", linewidths=1.5))
        self.fig.canvas.draw_idle()

    def show(self):
        """The figure's canvas with the message output below it (for a notebook cell)."""
        import ipywidgets

        return ipywidgets.VBox([self.fig.canvas, self.output])
