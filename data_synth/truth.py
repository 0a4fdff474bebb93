"""Ground truth of a synthesized dataset, and true correspondences between views.

A *view* is one image of one camera at one frame: ``(camera, frame)`` in
frame coordinates, or ``(camera, frame, parity)`` in the coordinates of the
field ``frame[parity::2]`` (interlaced datasets: each field was exposed at its
own time).  A surface point is a triangle of the studio mesh and barycentric
coordinates in it; since every triangle moves rigidly with one body part, the
same point can be posed at any time and projected into any camera.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from mocaplab.camera import Rig
from mocaplab.dataset import Dataset, DatasetMeta, MemoryDataset
from mocaplab.errors import DatasetError
from mocaplab.evaluate import point_mesh_distance

__all__ = ["Correspondence", "StudioTruth", "ViewKey"]


class ViewKey(NamedTuple):
    """``(camera, frame, parity)``; ``parity=None`` means frame coordinates."""

    camera: int | str
    frame: int
    parity: int | None = None


class Correspondence(NamedTuple):
    """Result of :meth:`StudioTruth.correspond` for N pixels.

    xy : (N, 2) position in the destination view (NaN where the source pixel
    sees no body); visible : (N,) the point is seen (not occluded, inside the
    image) in the destination view; xyz : (N, 3) world position at the
    destination time; depth : (N,) camera-frame Z in the destination camera.
    """

    xy: np.ndarray
    visible: np.ndarray
    xyz: np.ndarray
    depth: np.ndarray


@dataclass
class StudioTruth:
    """Everything true about a studio dataset, read lazily from its ``truth/`` folder.

    Attributes
    ----------
    meta : DatasetMeta
    rig : Rig
        True rig in frame coordinates.
    times : ndarray, shape (T, 2)
        Exposure time of field parity 0 and 1 of every frame (equal when
        progressive), seconds.
    states : ndarray, shape (T, 2, D)
        True ``S_motion`` at those times; ``scales`` (P,) is ``S_skel``.
    part_transforms : ndarray, shape (T, 2, P, 4, 4)
        World-from-part transforms at those times.
    faces, vertex_part, rest_vertices :
        The studio mesh (rest vertices in part coordinates).
    """

    dataset: Dataset
    meta: DatasetMeta
    rig: Rig
    times: np.ndarray
    states: np.ndarray
    scales: np.ndarray
    dof_names: list
    part_names: list
    part_transforms: np.ndarray
    joints: np.ndarray
    faces: np.ndarray
    vertex_part: np.ndarray
    rest_vertices: np.ndarray
    cache_size: int = 64

    @classmethod
    def load(cls, dataset: Dataset | MemoryDataset | str) -> StudioTruth:
        """The truth of a synthetic dataset (a folder, its path, or the in-memory twin)."""
        ds = dataset if isinstance(dataset, Dataset | MemoryDataset) else Dataset(dataset)
        if not (ds.has_arrays("truth/states") and ds.has_rig("truth/rig.json")):
            raise DatasetError(f"{ds!r}: no truth/states.npz and truth/rig.json (not a synthetic "
                               "dataset)")
        meta = ds.load_meta()
        st = ds.load_arrays("truth/states")
        mesh = ds.load_arrays("truth/mesh")
        obj = cls(ds, meta, ds.load_rig("truth/rig.json"), st["times"], st["states"],
                  st["scales"], [str(x) for x in st["dof_names"]],
                  [str(x) for x in st["part_names"]], st["part_transforms"], st["joints"],
                  mesh["faces"], mesh["vertex_part"], mesh["rest_vertices"])
        obj._maps = OrderedDict()
        return obj

    # -- basic look-ups ---------------------------------------------------------
    def camera_index(self, camera: int | str) -> int:
        return self.rig.index(camera) if isinstance(camera, str) else int(camera)

    def time_index(self, parity: int) -> int:
        """Which column of ``times`` a row of this parity was exposed at."""
        return int(parity) if self.meta.interlaced else 0

    def posed_vertices(self, frame: int, parity: int = 0) -> np.ndarray:
        """World positions of the mesh vertices at a field's time, (V, 3)."""
        T = self.part_transforms[frame, self.time_index(parity)][self.vertex_part]
        return np.einsum("vij,vj->vi", T[:, :3, :3], self.rest_vertices) + T[:, :3, 3]

    def face_neighbours(self) -> np.ndarray:
        """For every face the faces across its three edges (-1 on an open edge), (F, 3)."""
        if getattr(self, "_adj", None) is None:
            F = self.faces
            e = np.sort(np.stack([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]], 1), axis=2)
            e = e.reshape(-1, 2)
            key = e[:, 0].astype(np.int64) * (F.max() + 1) + e[:, 1]
            order = np.argsort(key, kind="stable")
            ks = key[order]
            adj = np.full(len(key), -1)
            same = ks[1:] == ks[:-1]
            a, b = order[:-1][same], order[1:][same]
            adj[a] = b // 3
            adj[b] = a // 3
            self._adj = adj.reshape(-1, 3)
        return self._adj

    def maps(self, camera: int | str, frame: int) -> dict[str, np.ndarray]:
        """``tri`` (H, W) int32 (triangle at each pixel centre, -1 none) and ``depth`` (H, W).

        ``depth`` is the camera-frame Z of the body (inf elsewhere); with the
        photographic backdrop (``background = "photo"``) it is also the
        backdrop's where ``tri`` is -1, and ``backdrop`` (H, W) int8 names the
        backdrop plane seen (0 the wall, 1 the floor, 2... the panels; -1 the body).

        Rows of each parity were rendered at their own field's time.
        """
        c = self.camera_index(camera)
        key = (c, frame)
        if key not in self._maps:
            self._maps[key] = self.dataset.load_arrays(
                f"truth/maps/{self.rig[c].name}/{frame:06d}")
            while len(self._maps) > self.cache_size:
                self._maps.popitem(last=False)
        return self._maps[key]

    def body_mask(self, view: ViewKey) -> np.ndarray:
        """True where the view's pixel centres see the body, (H, W) or (H/2, W) for a field."""
        m = self.maps(view.camera, view.frame)["tri"] >= 0
        return m if view.parity is None else m[view.parity::2]

    def contour_distance(self, view: ViewKey, *, jump: float = 0.05) -> np.ndarray:
        """Distance in pixels from every pixel to the body's silhouette or to an occluding
        contour (a depth step over ``jump`` metres between neighbouring pixels), (H, W).

        0 on the background and on both pixels of a depth step; the body's pixels
        next to the background are at 1.
        """
        from scipy import ndimage

        maps = self.maps(view.camera, view.frame)
        tri, depth = maps["tri"], maps["depth"]
        if view.parity is not None:
            tri, depth = tri[view.parity::2], depth[view.parity::2]
        body = tri >= 0
        z = np.where(body, depth, np.nan)
        edge = ~body
        for axis in (0, 1):
            with np.errstate(invalid="ignore"):
                big = np.nan_to_num(np.abs(np.diff(z, axis=axis)), nan=0.0) > jump
            lo = [slice(None)] * 2
            hi = [slice(None)] * 2
            lo[axis], hi[axis] = slice(None, -1), slice(1, None)
            edge[tuple(lo)] |= big
            edge[tuple(hi)] |= big
        return ndimage.distance_transform_edt(~edge)

    # -- surface points --------------------------------------------------------------
    def _to_frame(self, view: ViewKey, xy):
        xy = np.array(xy, dtype=np.float64).reshape(-1, 2)
        if view.parity is not None:
            xy[:, 1] = 2.0 * xy[:, 1] + view.parity
        return xy

    def _rows(self, view: ViewKey, y):
        """Nearest pixel row (frame coordinates) of the view's own rows."""
        if view.parity is None or not self.meta.interlaced:
            return np.rint(y).astype(int)
        return 2 * np.rint((y - view.parity) / 2.0).astype(int) + view.parity

    def surface_points(self, view: ViewKey, xy):
        """The surface point each pixel position sees.

        Parameters
        ----------
        view : ViewKey
        xy : array_like, shape (N, 2)
            Sub-pixel positions in the view's coordinates.

        Returns
        -------
        tri : ndarray of int, shape (N,)
            Triangle (-1 where no body is seen at the nearest pixel centre).
        bary : ndarray, shape (N, 3)
            Barycentric coordinates of the ray's intersection with that
            triangle's plane (exact inside the triangle; at sub-pixel offsets
            that cross into a neighbour, the tangent-plane error is far below
            a thousandth of a pixel on this smooth mesh).
        xyz : ndarray, shape (N, 3)
            World position at the view's time.
        """
        view = ViewKey(*view)
        c = self.camera_index(view.camera)
        cam = self.rig[c]
        fxy = self._to_frame(view, xy)
        H, W = cam.height, cam.width
        rows = self._rows(view, fxy[:, 1])
        cols = np.rint(fxy[:, 0]).astype(int)
        n = len(fxy)
        m = self.maps(c, view.frame)["tri"]
        # Candidates: the triangles seen at the nearest pixel centre and its
        # neighbours (same field rows); the ray is cut with each one's plane and
        # the nearest hit inside its triangle wins.
        step = 2 if (view.parity is not None and self.meta.interlaced) else 1
        dr, dc = np.meshgrid([0, -step, step], [0, -1, 1], indexing="ij")
        rr = rows[:, None] + dr.ravel()[None]
        cc = cols[:, None] + dc.ravel()[None]
        ok = (rr >= 0) & (rr < H) & (cc >= 0) & (cc < W)
        cand = np.full(rr.shape, -1)
        cand[ok] = m[rr[ok], cc[ok]]
        centre_tri = cand[:, 0].copy()
        # ... and their neighbours across an edge: slivers at grazing angles
        # may cover no pixel centre at all.
        adj = self.face_neighbours()
        cand = np.concatenate([cand, np.where(cand[:, :, None] >= 0, adj[cand], -1)
                               .reshape(n, -1)], axis=1)
        tri = np.full(n, -1)
        bary = np.full((n, 3), np.nan)
        xyz = np.full((n, 3), np.nan)
        xn = cam.pixel_to_normalized(fxy)
        d = np.concatenate([xn, np.ones((n, 1))], 1) @ cam.R
        o = cam.centre
        best = np.full(n, np.inf)
        for parity in (0, 1):
            # Which time the rows of this parity were rendered at.
            if self.meta.interlaced:
                sel_rows = (rows % 2 == parity)
            else:
                sel_rows = np.full(n, parity == 0)
            if not np.any(sel_rows & (centre_tri >= 0)):
                continue
            V = self.posed_vertices(view.frame, parity)
            for k in range(cand.shape[1]):
                sel = sel_rows & (cand[:, k] >= 0) & (centre_tri >= 0)
                if not np.any(sel):
                    continue
                t_k = cand[sel, k]
                tv = V[self.faces[t_k]]
                e1, e2 = tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0]
                nrm = np.cross(e1, e2)
                s = np.einsum("ij,ij->i", nrm, tv[:, 0] - o) / np.einsum("ij,ij->i", nrm, d[sel])
                X = o + s[:, None] * d[sel]
                w = X - tv[:, 0]
                d00, d01, d11 = (np.einsum("ij,ij->i", e1, e1), np.einsum("ij,ij->i", e1, e2),
                                 np.einsum("ij,ij->i", e2, e2))
                d20, d21 = np.einsum("ij,ij->i", w, e1), np.einsum("ij,ij->i", w, e2)
                den = d00 * d11 - d01 * d01
                l1 = (d11 * d20 - d01 * d21) / den
                l2 = (d00 * d21 - d01 * d20) / den
                lam = np.stack([1 - l1 - l2, l1, l2], 1)
                inside = np.all(lam >= -1e-9, axis=1)
                # The centre pixel's triangle is the fallback (tangent plane).
                score = np.where(inside, s, np.inf if k else 1e30 + s)
                idx = np.nonzero(sel)[0]
                better = score < best[idx]
                j = idx[better]
                best[j] = score[better]
                tri[j] = t_k[better]
                bary[j] = lam[better]
                xyz[j] = X[better]
        return tri, bary, xyz

    def pose_surface_points(self, tri, bary, frame: int, parity: int = 0) -> np.ndarray:
        """World positions (N, 3) of surface points at another field's time (NaN for tri < 0)."""
        tri = np.asarray(tri)
        out = np.full((len(tri), 3), np.nan)
        ok = tri >= 0
        V = self.posed_vertices(frame, parity)
        out[ok] = np.einsum("nk,nki->ni", bary[ok], V[self.faces[tri[ok]]])
        return out

    def distance_to_mesh(self, points, frame: int, parity: int = 0, *, k: int = 12):
        """Distance (N,) of world points to the posed studio mesh at a field's time (metres).

        The exact point-to-triangle distance over the ``k`` triangles whose
        centroids are nearest (ample for points within a few centimetres of
        this finely meshed surface; farther points get an upper bound).
        """
        P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        out = np.full(len(P), np.nan)
        ok = np.isfinite(P).all(1)
        if not ok.any():
            return out
        out[ok] = point_mesh_distance(P[ok], self.posed_vertices(frame, parity), self.faces, k=k)
        return out

    def correspond(self, src: ViewKey, xy, dst: ViewKey, *, tol: float = 1e-4
                   ) -> Correspondence:
        """True positions in view ``dst`` of pixels ``xy`` of view ``src``.

        Parameters
        ----------
        src, dst : ViewKey
            E.g. ``ViewKey("center", 0, 0)`` for the odd field of frame 0.
        xy : array_like, shape (N, 2)
            Positions in ``src`` coordinates.
        tol : float
            A point is visible in ``dst`` when the ray through its projection
            meets the surface first within this many metres of the point (a
            ray cast against the triangles seen around that pixel).

        Returns
        -------
        Correspondence
        """
        src, dst = ViewKey(*src), ViewKey(*dst)
        tri, bary, _ = self.surface_points(src, xy)
        c = self.camera_index(dst.camera)
        cam = self.rig[c]
        parity = dst.parity if dst.parity is not None else self.meta.first_field
        X = self.pose_surface_points(tri, bary, dst.frame, parity)
        p = cam.project(X)
        if dst.parity is None and self.meta.interlaced:
            # In frame coordinates the time depends on the row a point lands on.
            other = self._rows(dst, p[:, 1]) % 2 != parity
            if np.any(other):
                X2 = self.pose_surface_points(tri[other], bary[other], dst.frame, 1 - parity)
                X[other] = X2
                p[other] = cam.project(X2)
        depth = cam.world_to_camera(X)[:, 2]
        inside = np.isfinite(p).all(1)
        inside[inside] = cam.in_image(p[inside])
        # Visible when the ray through the projection hits this very point first.
        visible = np.zeros(len(p), bool)
        if np.any(inside):
            q = p[inside].copy()
            if dst.parity is not None:
                q[:, 1] = (q[:, 1] - dst.parity) / 2.0
            _, _, hit = self.surface_points(dst, q)
            visible[inside] = np.linalg.norm(hit - X[inside], axis=1) < tol
        out = p.copy()
        if dst.parity is not None:
            out[:, 1] = (out[:, 1] - dst.parity) / 2.0
        return Correspondence(out, visible & (tri >= 0), X, depth)
