"""Poses, rigid transforms and the pinhole camera (conventions: docs/data-format.md).

Units are metres. A :class:`Pose` ``(p, q)`` maps points of a part frame into the robot world frame,
``x_world = R(q) x_part + p``; quaternions are stored scalar-last (``qx, qy, qz, qw``, scipy's order).
Camera frames follow OpenCV: x right, y down, z forward. Rotations go through
:class:`scipy.spatial.transform.Rotation`; nothing here re-implements quaternion algebra.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from tipseg.errors import QuaternionError

#: A quaternion further than this from unit norm is an error; closer, it is normalised.
QUATERNION_NORM_TOLERANCE = 1e-3


def normalize_quaternion(q, tol: float = QUATERNION_NORM_TOLERANCE, where: str | None = None) -> np.ndarray:
    """Return ``q / |q|`` if ``| |q| - 1 | <= tol``, else raise :class:`QuaternionError` naming ``where``."""
    q = np.asarray(q, dtype=np.float64).reshape(4)
    norm = float(np.linalg.norm(q))
    if not np.isfinite(norm) or abs(norm - 1.0) > tol:
        raise QuaternionError(f"quaternion {np.round(q, 6).tolist()} has norm {norm:.6f}, not 1 (tolerance {tol})", where)
    return q / norm


@dataclass(frozen=True)
class Pose:
    """A rigid transform ``T = [R(q) | p]`` from a local frame to a parent (world) frame."""

    position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    quaternion: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0]))

    def __post_init__(self):
        object.__setattr__(self, "position", np.asarray(self.position, dtype=np.float64).reshape(3))
        object.__setattr__(self, "quaternion", normalize_quaternion(self.quaternion))

    # construction -----------------------------------------------------------------------------------
    @classmethod
    def identity(cls) -> Pose:
        return cls()

    @classmethod
    def from_matrix(cls, T) -> Pose:
        T = np.asarray(T, dtype=np.float64)
        return cls(T[:3, 3], Rotation.from_matrix(T[:3, :3]).as_quat())

    @classmethod
    def from_rotation(cls, rotation: Rotation, position=(0.0, 0.0, 0.0)) -> Pose:
        return cls(position, rotation.as_quat())

    @classmethod
    def from_row(cls, x, y, z, qx, qy, qz, qw, where: str | None = None) -> Pose:
        """A pose from a kinematics row; a near-unit quaternion is normalised, a far one raises."""
        return cls((x, y, z), normalize_quaternion((qx, qy, qz, qw), where=where))

    # views ------------------------------------------------------------------------------------------
    @property
    def rotation(self) -> Rotation:
        return Rotation.from_quat(self.quaternion)

    @property
    def matrix(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.rotation.as_matrix()
        T[:3, 3] = self.position
        return T

    def as_row(self) -> tuple[float, ...]:
        """``(x, y, z, qx, qy, qz, qw)``, the kinematics.csv column order."""
        return (*map(float, self.position), *map(float, self.quaternion))

    # algebra ----------------------------------------------------------------------------------------
    def __matmul__(self, other: Pose) -> Pose:
        """Composition ``self ∘ other``: ``(A @ B).matrix == A.matrix @ B.matrix``."""
        return Pose(self.rotation.apply(other.position) + self.position, (self.rotation * other.rotation).as_quat())

    def inverse(self) -> Pose:
        inv = self.rotation.inv()
        return Pose(-inv.apply(self.position), inv.as_quat())

    def transform_points(self, points) -> np.ndarray:
        """Map an (N, 3) array of local points into the parent frame."""
        return self.rotation.apply(np.asarray(points, dtype=np.float64).reshape(-1, 3)) + self.position

    def distance_to(self, other: Pose) -> tuple[float, float]:
        """(translation distance in metres, rotation angle in radians) between two poses."""
        dt = float(np.linalg.norm(self.position - other.position))
        dr = float((self.rotation.inv() * other.rotation).magnitude())
        return dt, dr


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> Pose:
    """Camera pose (OpenCV axes) at ``eye`` looking at ``target``; image 'up' is as close to ``up`` as possible."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking along `up`: pick any perpendicular
        x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return Pose(eye, Rotation.from_matrix(np.stack([x, y, z], axis=1)).as_quat())


@dataclass(frozen=True)
class PinholeCamera:
    """Pinhole intrinsics ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` for a ``width x height`` image.

    A camera-frame point ``X = (x, y, z)`` projects to ``u = fx x / z + cx``, ``v = fy y / z + cy``;
    pixel centres are at integer + 0.5 coordinates (pixel (0, 0) covers [0, 1) x [0, 1)).

    ``distortion``: OpenCV's lens model ``(k1, k2, p1, p2[, k3])`` on the normalised coordinates
    ``(x', y') = (x / z, y / z)``, ``r^2 = x'^2 + y'^2``::

        x'' = x' (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x' y' + p2 (r^2 + 2 x'^2)
        y'' = y' (1 + k1 r^2 + k2 r^4 + k3 r^6) + p1 (r^2 + 2 y'^2) + 2 p2 x' y'

    and then ``u = fx x'' + cx``, ``v = fy y'' + cy``: the images stay as the camera took them (and the
    labels as drawn on them); :meth:`project`, :meth:`pixel_rays` and the renderer distort instead.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, ...] = ()

    def __post_init__(self):
        if not (self.fx > 0 and self.fy > 0 and self.width > 0 and self.height > 0):
            raise ValueError(f"invalid camera: fx, fy, width, height must be positive ({self})")
        d = tuple(float(c) for c in self.distortion)
        if len(d) not in (0, 4, 5) or not all(np.isfinite(d)):
            raise ValueError(f"distortion {list(self.distortion)}: expected OpenCV's [k1, k2, p1, p2] or "
                             "[k1, k2, p1, p2, k3], finite numbers")
        object.__setattr__(self, "distortion", d if any(d) else ())  # all zeros = none

    @property
    def distorted(self) -> bool:
        return bool(self.distortion)

    @property
    def undistorted(self) -> PinholeCamera:
        """The same intrinsics without the lens distortion."""
        return PinholeCamera(self.fx, self.fy, self.cx, self.cy, self.width, self.height)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, factor: float) -> PinholeCamera:
        """The same camera for an image resized by ``factor`` (0.5 = half size)."""
        w, h = max(1, round(self.width * factor)), max(1, round(self.height * factor))
        sx, sy = w / self.width, h / self.height  # the distortion acts on normalised coordinates: unchanged
        return PinholeCamera(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, w, h, self.distortion)

    def sampled(self, rows: np.ndarray, cols: np.ndarray) -> PinholeCamera | None:
        """The camera whose pixel (i, j) has the centre of this camera's pixel (rows[i], cols[j]), when rows
        and cols are evenly spaced (else None, and None for a distorted camera): rendering it gives exactly
        ``render(self)[rows][:, cols]``."""
        if self.distorted:
            return None
        def axis(idx: np.ndarray, f: float, c: float):
            idx = np.asarray(idx)
            step = int(idx[1] - idx[0]) if len(idx) > 1 else 1
            if step < 1 or np.any(idx != idx[0] + step * np.arange(len(idx))):
                return None
            # centre of pixel k = (step k + idx[0]) + 0.5 in this camera  <=>  u' = (u - idx[0] - 0.5) / step + 0.5
            return f / step, (c - idx[0] - 0.5) / step + 0.5

        ax, ay = axis(cols, self.fx, self.cx), axis(rows, self.fy, self.cy)
        if ax is None or ay is None:
            return None
        return PinholeCamera(ax[0], ay[0], ax[1], ay[1], len(cols), len(rows))

    def project(self, points_cam) -> tuple[np.ndarray, np.ndarray]:
        """Project (N, 3) camera-frame points: returns ``(uv (N, 2), z (N,))``; uv is NaN where z <= 0."""
        p = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            if self.distorted:
                import cv2

                front = p.copy()
                front[z <= 0] = (0.0, 0.0, 1.0)  # projected and then discarded
                uv = cv2.projectPoints(front, np.zeros(3), np.zeros(3), self.K, np.asarray(self.distortion))[0]
                uv = uv.reshape(-1, 2)
            else:
                uv = np.stack([self.fx * p[:, 0] / z + self.cx, self.fy * p[:, 1] / z + self.cy], axis=1)
        uv[z <= 0] = np.nan
        return uv, z

    def normalised(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) pixel coordinates -> (N, 2) normalised ray coordinates ``(x / z, y / z)``, undoing the
        distortion (OpenCV's iterative ``undistortPoints``, run to convergence rather than its default 5 steps)."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        if not self.distorted:
            return (uv - (self.cx, self.cy)) / (self.fx, self.fy)
        import cv2

        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-6)  # EPS: pixels of reprojection
        return cv2.undistortPoints(uv.reshape(-1, 1, 2), self.K, np.asarray(self.distortion), None, None, None,
                                   criteria).reshape(-1, 2)

    def pinhole_canvas(self) -> tuple[PinholeCamera, np.ndarray, np.ndarray]:
        """For a distorted camera: ``(canvas, rows, cols)``, an undistorted camera with the same focal lengths
        whose image covers every pixel's ray, and for each of this camera's pixels the canvas pixel its
        centre's ray passes through, so that ``image = canvas_image[rows, cols]`` (nearest, exact to half a
        canvas pixel). Cached per camera."""
        return _pinhole_canvas(self)

    def pixel_rays(self, pose: Pose | None = None, pixels: np.ndarray | None = None) -> np.ndarray:
        """Rays ``(ox, oy, oz, dx, dy, dz)`` through pixel centres, in the world frame if ``pose`` is given.

        ``pixels`` is an optional (N, 2) integer array of (u, v) to cast; default: every pixel, returned
        as (H, W, 6). Directions are not normalised (z = 1 in the camera frame), so a ray's hit
        distance ``t`` is the depth ``z`` of the hit point.
        """
        if pixels is None:
            v, u = np.mgrid[0 : self.height, 0 : self.width]
            shape = (self.height, self.width, 6)
        else:
            u, v = pixels[:, 0], pixels[:, 1]
            shape = (len(pixels), 6)
        if self.distorted:
            xy = self.normalised(np.stack([u.ravel() + 0.5, v.ravel() + 0.5], axis=1))
            d = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
        else:
            d = np.stack([(u + 0.5 - self.cx) / self.fx, (v + 0.5 - self.cy) / self.fy, np.ones(u.shape)], axis=-1)
            d = d.reshape(-1, 3)
        o = np.zeros_like(d)
        if pose is not None:
            d = pose.rotation.apply(d)
            o = o + pose.position
        return np.concatenate([o, d], axis=1).reshape(shape).astype(np.float32)

    def to_dict(self) -> dict:
        d = {"fx": float(self.fx), "fy": float(self.fy), "cx": float(self.cx), "cy": float(self.cy),
             "width": int(self.width), "height": int(self.height)}
        if self.distorted:
            d["distortion"] = list(self.distortion)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> PinholeCamera:
        return cls(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]), int(d["width"]), int(d["height"]),
                   tuple(d.get("distortion") or ()))


#: a distorted camera whose pinhole canvas would exceed this many times its own size in either direction
#: has a distortion model that folds over inside the image (OpenCV's polynomial is not monotonic far out)
MAX_CANVAS_FACTOR = 4


@functools.lru_cache(maxsize=16)
def _pinhole_canvas(camera: PinholeCamera) -> tuple[PinholeCamera, np.ndarray, np.ndarray]:
    v, u = np.mgrid[0 : camera.height, 0 : camera.width]
    xy = camera.normalised(np.stack([u.ravel() + 0.5, v.ravel() + 0.5], axis=1))
    pu, pv = camera.fx * xy[:, 0] + camera.cx, camera.fy * xy[:, 1] + camera.cy  # undistorted pixel coordinates
    back = camera.project(np.concatenate([xy, np.ones((len(xy), 1))], axis=1))[0] if np.isfinite(xy).all() else None
    if back is None or np.abs(back - np.stack([u.ravel() + 0.5, v.ravel() + 0.5], axis=1)).max() > 0.1:
        raise ValueError(f"distortion {list(camera.distortion)} cannot be undone at every pixel of a "
                         f"{camera.width}x{camera.height} image (the model folds over inside it): the coefficients are "
                         "wrong, in another model than OpenCV's, or for another image size")
    u0, v0 = int(np.floor(pu.min())), int(np.floor(pv.min()))
    w, h = int(np.floor(pu.max())) - u0 + 1, int(np.floor(pv.max())) - v0 + 1
    if w > MAX_CANVAS_FACTOR * camera.width or h > MAX_CANVAS_FACTOR * camera.height:
        raise ValueError(f"distortion {list(camera.distortion)} undistorts a {camera.width}x{camera.height} image to "
                         f"{w}x{h} pixels: the coefficients are wrong (or in another model than OpenCV's)")
    canvas = PinholeCamera(camera.fx, camera.fy, camera.cx - u0, camera.cy - v0, w, h)
    cols = (np.floor(pu).astype(np.intp) - u0).reshape(camera.height, camera.width)
    rows = (np.floor(pv).astype(np.intp) - v0).reshape(camera.height, camera.width)
    rows.flags.writeable = cols.flags.writeable = False
    return canvas, rows, cols


def default_endoscope_camera(width: int = 1280, height: int = 960, fov_deg: float = 70.0) -> PinholeCamera:
    """A da Vinci-like endoscope: ``fov_deg`` horizontal field of view, square pixels, centred principal point."""
    fx = (width / 2) / np.tan(np.deg2rad(fov_deg) / 2)
    return PinholeCamera(fx, fx, width / 2, height / 2, width, height)


@functools.lru_cache(maxsize=64)
def nearest_index(n_src: int, n_dst: int) -> np.ndarray:
    """For each of ``n_dst`` output pixels, the source pixel that OpenCV's ``INTER_NEAREST`` resize from
    ``n_src`` pixels reads (``floor(x * n_src / n_dst)`` up to its rounding; asked of OpenCV itself)."""
    import cv2

    src = np.arange(n_src, dtype=np.float32)[None, :]
    out = cv2.resize(src, (n_dst, 1), interpolation=cv2.INTER_NEAREST)[0].astype(np.intp)
    out.flags.writeable = False
    return out
