"""Clicks a person makes: seed points in the camera images; a pose and shape poser.

The picking logic lives in :class:`SeedPicker`, a plain Python object (which
camera, which point, LSM refinement, undo); :class:`SeedPickerWidget` is a
thin adapter that draws the images with matplotlib and forwards clicks.  In
JupyterLab use ``%matplotlib widget`` (ipympl) before creating it; clicks made
while a toolbar tool (zoom, pan) is active are ignored.  Everything a click
does can be done from Python with :meth:`SeedPicker.click`.

:class:`BodyPoser` holds a body model's pose and shape parameters and the
surface they make; :meth:`BodyPoser.widget` shows sliders for a few of them
beside a plotly 3-D view that follows (plotly's FigureWidget, which needs
``anywidget``).  :meth:`BodyPoser.set` does from Python what a slider does,
and moves the slider with it.
"""

from __future__ import annotations

import numpy as np

from .camera import Rig
from .errors import ConfigError, check_array
from .surface import Seeds, SurfaceConfig, refine_seeds

__all__ = ["BodyPoser", "JointPlacer", "JointPlacerWidget", "SeedPicker", "SeedPickerWidget"]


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
        The template camera (default :func:`mocaplab.camera.default_template`).
    """

    def __init__(self, images, rig: Rig | None = None, *, template: int | None = None,
                 config: SurfaceConfig | None = None):
        self.images = list(check_array("images", images, ("C", "H", "W"), dtype=None))
        self.rig = rig
        self.template = Seeds.empty(self.n_cameras, template).template  # checked, or the default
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
            raise ConfigError(f"camera: expected 0..{self.n_cameras - 1}, got {camera}")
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
        approx = np.array([[self.clicks[c][k]] for c in range(self.n_cameras)])  # (C, 1, 2)
        seeds, _ = refine_seeds(self.images, self.rig, approx, template=self.template,
                                config=self.config)
        self.refined[k] = seeds.xy[:, 0]

    def seeds(self) -> Seeds:
        """The seeds matched in every camera, ready for :func:`mocaplab.surface.measure`."""
        ks = [k for k, v in sorted(self.refined.items()) if np.isfinite(v).all()]
        if not ks:
            return Seeds.empty(self.n_cameras, self.template)
        return Seeds(np.stack([self.refined[k] for k in ks], axis=1), self.template)  # (C, K, 2)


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


class JointPlacer:
    """The approximate positions of a few key joints, clicked in every camera of one frame.

    The fitting's initialisation (the paper, section 4.2: "the user specify an
    approximate posture and position of the model in the first frame").  One
    joint is *current*; a click in a camera places it there (a second click in
    the same camera moves it), and once it is placed in every camera the next
    joint not yet placed becomes current.  :meth:`clicks` gives them as
    :class:`mocaplab.fitting.initial.Clicks`, :meth:`save` writes
    ``clicks.json``.

    Parameters
    ----------
    images : sequence of C images (H, W)
        The processed images of one frame (fields of interlaced video).
    frame : int
    joints : sequence of str
        The joints to place, named by the part whose proximal end each is
        (default :data:`mocaplab.fitting.initial.CLICK_JOINTS`).
    """

    def __init__(self, images, *, frame: int = 0, joints=None):
        from .fitting.initial import CLICK_JOINTS

        self.images = list(check_array("images", images, ("C", "H", "W"), dtype=None))
        self.frame = int(frame)
        self.joints = tuple(CLICK_JOINTS if joints is None else joints)
        if not self.joints or len(set(self.joints)) != len(self.joints):
            raise ConfigError(f"joints: expected distinct names, got {list(self.joints)}")
        self.xy = np.full((len(self.images), len(self.joints), 2), np.nan)
        self.current = 0
        self.history: list[tuple[int, int, np.ndarray]] = []

    @property
    def n_cameras(self) -> int:
        return len(self.images)

    @property
    def current_joint(self) -> str:
        return self.joints[self.current]

    def select(self, joint: str) -> None:
        """Make ``joint`` the current one."""
        if joint not in self.joints:
            raise ConfigError(f"joint: expected one of {list(self.joints)}, got {joint!r}")
        self.current = self.joints.index(joint)

    def click(self, camera: int, x: float, y: float) -> str:
        """Place the current joint in ``camera``; returns the joint placed."""
        if not 0 <= camera < self.n_cameras:
            raise ConfigError(f"camera: expected 0..{self.n_cameras - 1}, got {camera}")
        k = self.current
        self.history.append((camera, k, self.xy[camera, k].copy()))
        self.xy[camera, k] = (float(x), float(y))
        if np.isfinite(self.xy[:, k]).all():
            todo = [j for j in range(len(self.joints)) if not np.isfinite(self.xy[:, j]).all()]
            if todo:
                self.current = next((j for j in todo if j > k), todo[0])
        return self.joints[k]

    def undo(self) -> None:
        """Take back the last click (the joint it placed becomes current again)."""
        if self.history:
            camera, k, old = self.history.pop()
            self.xy[camera, k] = old
            self.current = k

    def clicks(self):
        """The placed joints as :class:`~mocaplab.fitting.initial.Clicks` (unplaced ones left out)."""
        from .fitting.initial import Clicks

        seen = np.isfinite(self.xy).all(axis=2).any(axis=0)
        return Clicks(self.frame, tuple(j for j, s in zip(self.joints, seen, strict=True) if s),
                      self.xy[:, seen], note="clicked in the joint placer")

    def save(self, dataset, name: str = "clicks.json") -> None:
        """Write the clicks into the dataset (``clicks.json``, read by the fitting stage)."""
        from .fitting.initial import clicks_to_dict

        dataset.save_json(name, clicks_to_dict(self.clicks(), list(dataset.load_meta().cameras)))


class JointPlacerWidget(SeedPickerWidget):
    """The images side by side with a choice of the joint being placed; a click places it.

    Orange circles with their names are the placed joints; the current joint's
    are filled.  Driven from Python by :meth:`click`, like a mouse click.
    """

    def __init__(self, placer: JointPlacer, *, titles=None, aspect: float = 1.0,
                 width: float = 14.0):
        super().__init__(placer, titles=titles, aspect=aspect, width=width)
        try:
            import ipywidgets

            self.choice = ipywidgets.Dropdown(options=list(placer.joints),
                                              value=placer.current_joint, description="joint")
            self.choice.observe(lambda change: self._choose(change["new"]), names="value")
        except ImportError:
            self.choice = None

    def _choose(self, joint: str) -> None:
        if joint != self.picker.current_joint:
            self.picker.select(joint)
            self.redraw()

    def redraw(self) -> None:
        for a in self._artists:
            a.remove()
        self._artists = []
        p = self.picker
        for c, ax in enumerate(self.axes):
            for k, joint in enumerate(p.joints):
                x, y = p.xy[c, k]
                if not np.isfinite(x):
                    continue
                now = k == p.current
                self._artists.append(ax.scatter([x], [y], s=60, edgecolors="#ff7f0e",
                                                facecolors="#ff7f0e" if now else "none",
                                                linewidths=1.5))
                self._artists.append(ax.annotate(joint, (x, y), color="#ff7f0e", fontsize=7,
                                                 xytext=(4, 4), textcoords="offset points"))
        if self.choice is not None and self.choice.value != p.current_joint:
            self.choice.value = p.current_joint
        self.fig.canvas.draw_idle()

    def show(self):
        """The joint choice, the figure's canvas and the message output (for a notebook cell)."""
        import ipywidgets

        return ipywidgets.VBox([w for w in (self.choice, self.fig.canvas, self.output)
                                if w is not None])


class BodyPoser:
    """A body model's pose and shape, and its layered skin, kept in step.

    Parameters
    ----------
    model : BodyModel
    theta : array_like, shape (D,), optional
        Starting pose (default the rest pose standing on the ground: ``root_tz``
        lifts the body until the lowest vertex of its rest skin is at z = 0).
    dofs, shapes : sequence of str
        The joint angles and shape parameters that get sliders.
    skin_options : dict, optional
        Keyword arguments of :func:`mocaplab.body.skin.layered_skin` (the
        default is a light skin that updates quickly).

    Notes
    -----
    The sliders show ``theta`` in degrees and the shape factors as they are;
    :meth:`set` moves them too, and a slider moved by hand calls :meth:`set`,
    so the skin is rebuilt once per change whichever side made it.
    """

    def __init__(self, model, theta=None, *,
                 dofs=("shoulder_l_abd", "elbow_l_flex", "hip_r_flex", "knee_r_flex", "lumbar_flex"),
                 shapes=("upper_arm_width", "thigh_depth", "chest_width"), skin_options=None):
        sk = model.skeleton
        self.model = model
        self.shape = model.unit_shape()
        for d in dofs:
            sk.dof_index(d)
        for g in shapes:
            if g not in model.shape_names:
                raise KeyError(f"shapes: no shape parameter {g!r}; they are {list(model.shape_names)}")
        self.dofs, self.shapes = tuple(dofs), tuple(shapes)
        self.skin_options = dict(sections=3, around=16, subdivisions=2) | dict(skin_options or {})
        self._figure = None
        self._sliders: dict = {}  # name -> (slider, model value -> slider value)
        self._syncing = False
        self.sliders: list = []
        self.theta = sk.rest_state() if theta is None else np.array(theta, dtype=np.float64)
        self.update()
        if theta is None:  # the rest skin, moved up so that its lowest vertex is on the ground
            self.theta[sk.dof_index("root_tz")] = -self.skin.vertices[:, 2].min()
            self.update()

    def set(self, **values) -> None:
        """Set joint angles (radians) and shape factors by name, move their sliders, rebuild the skin."""
        sk = self.model.skeleton
        for k, v in values.items():
            if k in self.model.shape_names:
                self.shape[self.model.shape_names.index(k)] = float(v)
            else:
                self.theta[sk.dof_index(k)] = float(v)
        self._syncing = True
        try:
            for k in values:
                if k in self._sliders:
                    slider, to_slider = self._sliders[k]
                    slider.value = to_slider(self._value(k))
        finally:
            self._syncing = False
        self.update()

    def _value(self, name: str) -> float:
        """The current joint angle (radians) or shape factor called ``name``."""
        if name in self.model.shape_names:
            return float(self.shape[self.model.shape_names.index(name)])
        return float(self.theta[self.model.skeleton.dof_index(name)])

    def _on_slider(self, name: str, value: float) -> None:
        if not self._syncing:  # a slider moved by set() has nothing more to do
            self.set(**{name: value})

    def update(self) -> None:
        from .body.skin import layered_skin

        self.skin = layered_skin(self.model, self.theta, shape=self.shape, **self.skin_options)
        if self._figure is not None:
            self._draw(self._figure)

    def _draw(self, fig) -> None:
        from .viz import bone_polyline

        V = self.skin.vertices.astype(np.float32)
        f = self.skin.faces
        bones = bone_polyline(self.model.skeleton, self.theta)
        with fig.batch_update():
            fig.data[0].update(x=V[:, 0], y=V[:, 1], z=V[:, 2], i=f[:, 0], j=f[:, 1], k=f[:, 2])
            fig.data[1].update(x=bones[:, 0], y=bones[:, 1], z=bones[:, 2])

    def figure(self):
        """A plain plotly figure of the current skin and skeleton (for reports)."""
        from .viz import mesh_trace, scene_figure, skeleton_trace

        return scene_figure([mesh_trace(self.skin.vertices, self.skin.faces, name="skin",
                                        opacity=0.7),
                             skeleton_trace(self.model.skeleton, self.theta)], height=550)

    def widget(self):
        """Sliders beside a live 3-D view (JupyterLab; not kept in offline HTML).

        The sliders start at the current pose and shape; ``self.sliders`` holds them.
        """
        import ipywidgets as w
        import plotly.graph_objects as go

        fig = go.FigureWidget(self.figure())
        self._figure = fig
        sk = self.model.skeleton
        style = {"description_width": "120px"}
        self._sliders = {}
        for d in self.dofs:
            lo, hi = np.rad2deg(sk.limits[sk.dof_index(d)])
            s = w.FloatSlider(value=np.rad2deg(self._value(d)), min=lo, max=hi, step=1.0,
                              description=d, continuous_update=False, style=style)
            s.observe(lambda ch, d=d: self._on_slider(d, np.deg2rad(ch["new"])), names="value")
            self._sliders[d] = (s, np.rad2deg)
        for g in self.shapes:
            s = w.FloatSlider(value=self._value(g), min=0.6, max=1.6, step=0.02, description=g,
                              continuous_update=False, style=style)
            s.observe(lambda ch, g=g: self._on_slider(g, ch["new"]), names="value")
            self._sliders[g] = (s, float)
        self.sliders = [s for s, _ in self._sliders.values()]
        return w.HBox([w.VBox(self.sliders), fig])
