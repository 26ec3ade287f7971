"""Kinematics rendering (paper section II-B): robot kinematics + instrument meshes -> part mask R.

Each instrument part is posed by its kinematics pose, expressed in the camera frame and ray cast with
Open3D's ``RaycastingScene`` through a pinhole camera. The paper's two speed-ups are both here:

* quadric decimation of every mesh by a rate (10 by default), done once per mesh and cached;
* rendering at ``1/s`` of the image size (s = 2 by default), then a nearest-neighbour resize.

A camera with lens distortion (OpenCV's k1, k2, p1, p2, k3) is rendered through its pinhole canvas: the
undistorted image that covers every pixel's ray is ray cast, and each distorted pixel reads the canvas pixel
its centre's ray passes through (the images and labels stay as the camera took them).

A third, exact one is ours: **ray culling**. Rays are cast only through pixels inside the projected convex
hull of some (decimated) mesh piece, which covers everything the piece can hit; all other pixels are
background without casting. Instruments are small in an endoscope image, so most rays are never cast.
The hull of a piece that reaches behind the camera is built from its vertices in front of the near plane
plus the points where its edges cross that plane (the projection of the clipped piece lies inside it).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from tipseg.config import RenderConfig
from tipseg.geometry import PinholeCamera, Pose, nearest_index
from tipseg.instruments.model import InstrumentModel
from tipseg.parts import PART_IDS

#: distance (m) in front of the camera below which geometry is clipped for the culling hulls
NEAR_PLANE = 1e-3
#: colours of the preview images (RGB): background, base, wrist, tip
PART_COLOURS = np.array([[0, 0, 0], [66, 135, 245], [250, 200, 40], [235, 50, 50]], np.uint8)


@dataclass(frozen=True)
class ArmState:
    """One instrument to render: its model, the world pose of each part frame, and its jaw opening."""

    model: InstrumentModel
    part_poses: dict[str, Pose]
    jaw: float | None = None


class RenderResult:
    """The rendered part mask R at full image size.

    ``labels``: (H, W) uint8, 0 background, 1 base, 2 wrist, 3 tip. ``arm_ids``: (H, W) int16, index into
    the rendered arms or -1. ``depth``: (H, W) float32 camera-frame z in metres where a ray was cast and
    hit, ``inf`` for background, ``nan`` where a label was filled without a ray (``cull_rays``).
    ``rays_cast``: how many rays were actually cast (after culling, at the reduced size).
    ``arm_ids`` and ``depth`` are resized to full size only when first read.
    """

    def __init__(self, labels: np.ndarray, arm_ids: np.ndarray, depth, rays_cast: int,
                 size: tuple[int, int] | None = None):
        self._size = size  # (width, height) to resize the lazy maps to, or None
        self.labels = _resize_nearest(labels, size)
        self._arm_ids, self._depth = arm_ids, depth  # depth: an array or a function making one
        self.rays_cast = rays_cast

    @property
    def arm_ids(self) -> np.ndarray:
        if self._size is not None and self._arm_ids.shape[::-1] != self._size:
            self._arm_ids = _resize_nearest(self._arm_ids, self._size)
        return self._arm_ids

    @property
    def depth(self) -> np.ndarray:
        if callable(self._depth):
            self._depth = self._depth()
        if self._size is not None and self._depth.shape[::-1] != self._size:
            self._depth = _resize_nearest(self._depth, self._size)
        return self._depth

    def preview(self, image: np.ndarray | None = None, alpha: float = 0.55) -> np.ndarray:
        """An RGB picture of the labels, blended over ``image`` if given."""
        return colour_labels(self.labels, image, alpha)


def _resize_nearest(a: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    if size is None or a.shape[::-1] == size:
        return a
    return cv2.resize(a, size, interpolation=cv2.INTER_NEAREST)


def colour_labels(labels: np.ndarray, image: np.ndarray | None = None, alpha: float = 0.55) -> np.ndarray:
    """Part colours for a label map, optionally blended over an RGB image where labels > 0."""
    colour = PART_COLOURS[np.clip(labels, 0, 3)]
    if image is None:
        return colour
    out = image.copy()
    fg = labels > 0
    out[fg] = (alpha * colour[fg] + (1 - alpha) * image[fg]).astype(np.uint8)
    return out


class KinematicsRenderer:
    """Renders part masks from kinematics; see the module docstring.

    >>> r = KinematicsRenderer(RenderConfig(decimation=10, scale=2))
    >>> res = r.render(camera, camera_pose, [ArmState(model, part_poses, jaw)])   # doctest: +SKIP
    """

    def __init__(self, config: RenderConfig | None = None, threads: int = 0):
        self.config = config or RenderConfig()
        self.threads = threads  # 0 = all cores (Open3D's default)
        self._directions: dict[PinholeCamera, np.ndarray] = {}

    def _ray_directions(self, camera: PinholeCamera) -> np.ndarray:
        """(H, W, 3) camera-frame directions through pixel centres (z = 1), cached per camera."""
        if camera not in self._directions:
            self._directions = {camera: camera.pixel_rays()[..., 3:].copy()}
        return self._directions[camera]

    # --------------------------------------------------------------------------------------------
    def render(self, camera: PinholeCamera, camera_pose: Pose, arms: Sequence[ArmState]) -> RenderResult:
        """Render every arm of one frame in one ray cast (all parts, all arms in one scene).

        With ``cull_rays``, a pixel whose covering hulls all belong to one part of one arm, and which lies
        inside the projection of a convex piece of it (its projected hull, less a one-pixel edge band),
        takes that label without a ray; rays are cast at every other pixel inside some hull.
        """
        cfg = self.config
        small = camera.scaled(1.0 / cfg.scale) if cfg.scale > 1 else camera
        if small.distorted:
            return self._distorted(small, camera_pose, arms, (camera.width, camera.height))
        return self._cast(small, camera_pose, arms, (camera.width, camera.height))

    def render_sampled(self, camera: PinholeCamera, camera_pose: Pose, arms: Sequence[ArmState],
                       rows: np.ndarray, cols: np.ndarray) -> RenderResult:
        """``render(camera, ...)`` read at the full-size pixel ``rows`` x ``cols`` (as a nearest-neighbour
        resize of it would read them), e.g. only the pixels a network's input takes.

        Exactly the same labels; when the pixels they come from in the 1/s render are evenly spaced, only
        those are rendered (for a 160x120 input from 1280x960 frames: 1/16 of the rays and culling work).
        """
        cfg = self.config
        small = camera.scaled(1.0 / cfg.scale) if cfg.scale > 1 else camera
        r = nearest_index(small.height, camera.height)[np.asarray(rows)]
        c = nearest_index(small.width, camera.width)[np.asarray(cols)]
        grid = small.sampled(r, c)
        if grid is not None:
            return self._cast(grid, camera_pose, arms, (grid.width, grid.height))
        full = (self._distorted if small.distorted else self._cast)(small, camera_pose, arms, (small.width, small.height))
        ix = np.ix_(r, c)
        return RenderResult(full.labels[ix], full.arm_ids[ix], lambda: full.depth[ix], full.rays_cast, None)

    def _distorted(self, small: PinholeCamera, camera_pose: Pose, arms: Sequence[ArmState], size: tuple[int, int]
                   ) -> RenderResult:
        """A distorted camera: render its pinhole canvas (culling and all), then read each pixel where its
        centre's ray meets the canvas (:meth:`PinholeCamera.pinhole_canvas`)."""
        canvas, rows, cols = small.pinhole_canvas()
        flat = self._cast(canvas, camera_pose, arms, (canvas.width, canvas.height))
        return RenderResult(flat.labels[rows, cols], flat.arm_ids[rows, cols], lambda: flat.depth[rows, cols],
                            flat.rays_cast, None if (small.width, small.height) == tuple(size) else size)

    def _cast(self, small: PinholeCamera, camera_pose: Pose, arms: Sequence[ArmState], size: tuple[int, int]
              ) -> RenderResult:
        """Render at ``small``'s pixels; the result is read at ``size`` (width, height), nearest-neighbour."""
        cfg = self.config
        world_to_cam = camera_pose.inverse().matrix
        key_of, pieces = [], []  # key = 4 * arm + part label (>= 1), per piece
        for arm_index, arm in enumerate(arms):
            convex = arm.model.convex_pieces(cfg.decimation)
            for k, (piece, v, f, T) in enumerate(arm.model.piece_transforms(arm.part_poses, arm.jaw, cfg.decimation)):
                T = world_to_cam @ T
                v_cam = (v @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
                if np.all(v_cam[:, 2] <= NEAR_PLANE):
                    continue  # wholly behind the camera
                key_of.append(4 * arm_index + PART_IDS[piece.part])
                pieces.append((v_cam, f, convex[k]))
        h, w = small.height, small.width
        key_type = np.uint8 if 4 * len(arms) < 256 else np.int32
        keys = np.zeros((h, w), key_type)
        u_idx = v_idx = np.zeros(0, np.int64)
        t_hit = np.zeros(0, np.float32)
        if pieces:
            if cfg.cull_rays:
                cast, keys = _culling_masks(small, pieces, key_of, key_type)
            else:
                cast = np.ones((h, w), bool)
            v_idx, u_idx = np.nonzero(cast)
            if len(u_idx):
                # all pieces in one mesh (one BVH); a triangle's key says which arm and part it belongs to
                offsets = np.cumsum([0] + [len(v) for v, _, _ in pieces])
                vertices = np.concatenate([v for v, _, _ in pieces])
                triangles = np.concatenate([f + o for (_, f, _), o in zip(pieces, offsets)]).astype(np.uint32)
                triangle_key = np.repeat(np.asarray(key_of, key_type), [len(f) for _, f, _ in pieces])
                scene = o3d.t.geometry.RaycastingScene()
                scene.add_triangles(o3d.core.Tensor(vertices), o3d.core.Tensor(triangles))
                d = self._ray_directions(small)[v_idx, u_idx]
                rays = np.concatenate([np.zeros_like(d), d], axis=1)  # origin = camera centre
                ans = scene.cast_rays(o3d.core.Tensor(rays), nthreads=self.threads)
                t_hit = ans["t_hit"].numpy()  # directions have z = 1: t is the depth (inf on a miss)
                hit = np.isfinite(t_hit)
                keys[v_idx[hit], u_idx[hit]] = triangle_key[ans["primitive_ids"].numpy()[hit]]

        def depth() -> np.ndarray:
            out = np.where(keys > 0, np.float32(np.nan), np.float32(np.inf))
            out[v_idx, u_idx] = t_hit
            return out

        if key_type is np.uint8:  # OpenCV's table look-up: much faster than numpy fancy indexing
            labels = cv2.LUT(keys, _KEY_TO_LABEL)
            arm_ids = cv2.LUT(keys, _KEY_TO_ARM).astype(np.int16) - 1
        else:
            labels = (keys % 4).astype(np.uint8)
            arm_ids = np.where(keys > 0, keys // 4, -1).astype(np.int16)
        return RenderResult(labels, arm_ids, depth, len(u_idx), None if (w, h) == tuple(size) else size)

    def render_frame(self, camera: PinholeCamera, kinematics, instruments: dict[str, InstrumentModel]
                     ) -> RenderResult:
        """Render a :class:`tipseg.data.FrameKinematics`; ``arm_ids`` index the arms sorted by name
        (the LabelMe ``group_id`` convention)."""
        arms = [ArmState(instruments[a.instrument_type], a.parts, a.jaw)
                for _, a in sorted(kinematics.arms.items())]
        return self.render(camera, kinematics.camera, arms)


_KERNEL = np.ones((3, 3), np.uint8)
_SHIFT = 8  # sub-pixel bits of the hull polygons


_KEY_TO_LABEL = (np.arange(256) % 4).astype(np.uint8)
_KEY_TO_ARM = np.where(np.arange(256) > 0, np.arange(256) // 4 + 1, 0).astype(np.uint8)  # arm + 1


def _culling_masks(camera: PinholeCamera, pieces, key_of: list[int], key_type=np.int32
                   ) -> tuple[np.ndarray, np.ndarray]:
    """``(cast, keys)``: where rays must be cast, and the keys (4 arm + label) known without a ray."""
    h, w = camera.height, camera.width
    owner = np.zeros((h, w), np.int32)  # 0 uncovered, key if one key covers the pixel, -1 if several
    sure = np.zeros((h, w), bool)  # inside a convex piece's projection for certain
    for (v_cam, f, convex), key in zip(pieces, key_of):
        hull = projected_hull(camera, v_cam, f)
        if hull is None:
            continue
        x, y, bw, bh = cv2.boundingRect(hull >> _SHIFT)
        x0, y0, x1, y1 = max(x - 1, 0), max(y - 1, 0), min(x + bw + 2, w), min(y + bh + 2, h)
        if x0 >= x1 or y0 >= y1:
            continue  # outside the view
        sub = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.fillConvexPoly(sub, hull - (np.array([x0, y0], np.int32) << _SHIFT), 1, cv2.LINE_8, _SHIFT)
        inside = sub.astype(bool)
        own = owner[y0:y1, x0:x1]
        own[inside & (own != key) & (own != 0)] = -1
        own[inside & (own == 0)] = key
        if convex:
            sure[y0:y1, x0:x1] |= cv2.erode(sub, _KERNEL).astype(bool)
    # OpenCV's filling is conservative (it covers every pixel whose centre is inside the polygon, and some
    # edge pixels more), so nothing outside the hulls can be hit, and an eroded hull of a convex piece lies
    # inside its true projection (checked against exact centre tests on random polygons, and against
    # unculled rendering in tests/test_render.py).
    known = sure & (owner > 0)
    keys = np.zeros((h, w), key_type)
    keys[known] = owner[known]
    return (owner != 0) & ~known, keys


def fill_projected_hull(mask: np.ndarray, camera: PinholeCamera, v_cam: np.ndarray, triangles: np.ndarray,
                        value: int = 1) -> None:
    """Fill (conservatively) every pixel of ``mask`` that a camera-frame mesh can cover with ``value``."""
    hull = projected_hull(camera, v_cam, triangles)
    if hull is not None:
        cv2.fillConvexPoly(mask, hull, value, cv2.LINE_8, _SHIFT)


def projected_hull(camera: PinholeCamera, v_cam: np.ndarray, f: np.ndarray) -> np.ndarray | None:
    """Convex hull of the projection of the part of a mesh in front of the near plane.

    Returned as an int32 fixed-point pixel polygon with :data:`_SHIFT` fractional bits.
    """
    z = v_cam[:, 2]
    front = z > NEAR_PLANE
    points = [v_cam[front]]
    if not front.all():
        edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        a, b = v_cam[edges[:, 0]], v_cam[edges[:, 1]]
        crossing = (a[:, 2] > NEAR_PLANE) != (b[:, 2] > NEAR_PLANE)
        a, b = a[crossing], b[crossing]
        s = (NEAR_PLANE - a[:, 2]) / (b[:, 2] - a[:, 2])
        points.append(a + s[:, None] * (b - a))
    p = np.concatenate(points) if len(points) > 1 else points[0]
    uv = p[:, :2] / p[:, 2:3] * (camera.fx, camera.fy) + (camera.cx, camera.cy)
    if len(uv) < 3:
        return None
    # Pixel (u, v) covers [u, u+1) x [v, v+1) and its ray passes through its centre; OpenCV's drawing puts
    # pixel centres at integers, hence -0.5. A guard keeps coordinates in the range of its fixed-point
    # filling: points further than 2^22 px off-centre are pulled in radially. With the 1 mm near plane that
    # needs geometry over 9 m off-axis for a 1280 px camera, so in practice it never acts.
    uv = uv - 0.5
    limit = float(1 << 22)
    centre = np.array([camera.width / 2, camera.height / 2])
    off = uv - centre
    scale = np.maximum(np.abs(off).max(axis=1) / limit, 1.0)
    uv = centre + off / scale[:, None]
    return cv2.convexHull(np.round(uv * (1 << _SHIFT)).astype(np.int32))  # fixed point, _SHIFT bits
