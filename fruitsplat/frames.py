"""Coordinate frames: camera conventions (OpenCV <-> OpenGL) and similarity transforms between world frames.

The one world frame of a run is the frame of its input (the poses in `transforms.json`, or COLMAP's
world). Any normalisation a backend applies is a `Similarity` stored next to the data and inverted
before anything leaves the run, so exported points, fruit centres and cameras line up with the input.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Camera axes flip between OpenCV (x right, y down, z forward) and OpenGL (x right, y up, z backward).
CV_FROM_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def opengl_to_opencv_c2w(c2w_gl: np.ndarray) -> np.ndarray:
    """(..., 4, 4) OpenGL camera-to-world -> OpenCV camera-to-world (flip the camera's y and z axes)."""
    return c2w_gl @ CV_FROM_GL


def opencv_to_opengl_c2w(c2w_cv: np.ndarray) -> np.ndarray:
    """(..., 4, 4) OpenCV camera-to-world -> OpenGL camera-to-world; the flip is its own inverse."""
    return c2w_cv @ CV_FROM_GL


@dataclass(frozen=True)
class Similarity:
    """x_out = scale * R @ x_in + t. Identity by default."""

    scale: float = 1.0
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))  # (3, 3)
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))  # (3,)

    @staticmethod
    def from_matrix(m: np.ndarray) -> "Similarity":
        """From a 3x4 or 4x4 matrix [s*R | t]; the scale is recovered from the determinant."""
        m = np.asarray(m, dtype=np.float64)
        a = m[:3, :3]
        det = np.linalg.det(a)
        if not np.isfinite(det) or det <= 0:
            raise ValueError(f"not a similarity transform (det of 3x3 part = {det})")
        s = det ** (1.0 / 3.0)
        return Similarity(float(s), a / s, m[:3, 3].copy())

    @staticmethod
    def fit(src: np.ndarray, dst: np.ndarray) -> "Similarity":
        """The least-squares similarity taking points src (M, 3) onto dst (M, 3) (Umeyama 1991; M >= 3, not collinear)."""
        src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
        if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
            raise ValueError(f"a similarity needs >= 3 matched 3D points, got {src.shape} and {dst.shape}")
        mu_s, mu_d = src.mean(0), dst.mean(0)
        xs, xd = src - mu_s, dst - mu_d
        var = float((xs**2).sum() / len(src))
        u, sv, vt = np.linalg.svd(xd.T @ xs / len(src))
        if var <= 0 or sv[1] <= 1e-12 * sv[0]:
            raise ValueError("the points are coincident or collinear; their similarity is not determined")
        d = np.ones(3)
        d[2] = np.sign(np.linalg.det(u) * np.linalg.det(vt)) or 1.0  # a rotation, never a reflection
        rotation = u @ np.diag(d) @ vt
        scale = float((sv * d).sum() / var)
        return Similarity(scale, rotation, mu_d - scale * rotation @ mu_s)

    def matrix(self) -> np.ndarray:
        """4x4 homogeneous matrix."""
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m

    def inverse(self) -> "Similarity":
        r_inv = self.rotation.T
        return Similarity(1.0 / self.scale, r_inv, -(r_inv @ self.translation) / self.scale)

    def compose(self, first: "Similarity") -> "Similarity":
        """self ∘ first: apply `first`, then `self`."""
        return Similarity(
            self.scale * first.scale,
            self.rotation @ first.rotation,
            self.scale * self.rotation @ first.translation + self.translation,
        )

    def apply_points(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) points -> (..., 3)."""
        return self.scale * points @ self.rotation.T + self.translation

    def apply_lengths(self, lengths: np.ndarray | float) -> np.ndarray | float:
        return lengths * self.scale

    def apply_c2w(self, c2w: np.ndarray) -> np.ndarray:
        """(..., 4, 4) rigid camera-to-world -> camera-to-world in the output frame (stays rigid)."""
        out = np.array(c2w, dtype=np.float64, copy=True)
        out[..., :3, :3] = self.rotation @ c2w[..., :3, :3]
        out[..., :3, 3] = self.apply_points(c2w[..., :3, 3])
        return out

    def is_identity(self, tol: float = 1e-12) -> bool:
        return bool(np.allclose(self.matrix(), np.eye(4), atol=tol))


def check_rigid(c2w: np.ndarray, what: str, tol: float = 1e-2) -> np.ndarray:
    """Validate a 4x4 camera-to-world matrix and return it re-orthonormalised.

    Rounding in JSON files leaves rotations slightly off orthonormal: fixed silently up to `tol`.
    Anything worse (singular, scaled, sheared, NaN) is an error naming `what`.
    """
    m = np.asarray(c2w, dtype=np.float64)
    if m.shape != (4, 4):
        raise ValueError(f"{what}: expected a 4x4 matrix, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError(f"{what}: matrix has NaN or inf entries")
    r = m[:3, :3]
    det = np.linalg.det(r)
    if abs(det) < 1e-6:
        raise ValueError(f"{what}: rotation part is not invertible (det = {det:.3g})")
    deviation = np.abs(r.T @ r - np.eye(3)).max()
    if deviation > tol or det < 0:
        raise ValueError(
            f"{what}: rotation part is not a rotation (|RᵀR − I| = {deviation:.3g}, det = {det:.3g}); "
            "expected a rigid camera-to-world matrix"
        )
    u, _, vt = np.linalg.svd(r)
    out = m.copy()
    out[:3, :3] = u @ vt
    out[3] = [0.0, 0.0, 0.0, 1.0]
    return out


def look_at_c2w(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """(4, 4) OpenCV camera-to-world for a camera at `eye` looking at `target`, image 'up' toward `up`."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    forward = target - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:  # looking straight along `up`: any perpendicular will do
        right = np.cross(forward, np.array([1.0, 0.0, 0.0]))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, down, forward, eye
    return c2w
