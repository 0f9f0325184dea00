"""Rigid 2D transforms in the one convention every stage of grindstack uses.

Convention
----------
Image coordinates are ``(x, y)`` in pixels: ``x`` is the column, ``y`` the row, the
origin is the centre of the top-left pixel, ``y`` points down.  A rigid transform is
stored as ``(angle_deg, dx_px, dy_px)`` *about the image centre*
``c = ((width - 1) / 2, (height - 1) / 2)``::

    T(p) = R(angle) @ (p - c) + c + (dx, dy)

with ``R(a) = [[cos a, -sin a], [sin a, cos a]]``.  Because ``y`` points down, a positive
angle turns the picture clockwise on screen.

* The simulator's jitter of slice ``i`` is ``J_i``: a point ``p`` of the ideal
  (un-jittered) slice appears at ``J_i(p)`` in photo ``i``.
* Registration reports for slice ``i`` the transform ``G_i`` that maps photo ``i`` onto
  the datum photo ``d``: ``G_i = J_d o J_i^-1``.  ``transforms.tsv`` holds ``G_i``.

All functions are plain numpy and work on single transforms; they are tiny on purpose so
that the simulator (which makes the truth) and the registration (which estimates it)
share one definition.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from grindstack.params import RegisterParams

__all__ = ["Rigid", "registration_from_jitter", "warp_matrix_for_output"]

_REGISTER = RegisterParams()  # the defaults: the config schema's


@dataclass(frozen=True)
class Rigid:
    """A rigid transform about ``centre``: ``T(p) = R(angle) (p - c) + c + (dx, dy)``."""

    angle_deg: float
    dx_px: float
    dy_px: float
    centre: tuple[float, float]

    @staticmethod
    def identity(centre: tuple[float, float]) -> Rigid:
        return Rigid(0.0, 0.0, 0.0, (float(centre[0]), float(centre[1])))

    def matrix(self) -> np.ndarray:
        """3x3 homogeneous matrix acting on column vectors ``(x, y, 1)``."""
        a = np.deg2rad(self.angle_deg)
        r = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        c = np.asarray(self.centre, dtype=float)
        m = np.eye(3)
        m[:2, :2] = r
        m[:2, 2] = c - r @ c + np.array([self.dx_px, self.dy_px])
        return m

    @staticmethod
    def from_matrix(m: np.ndarray, centre: tuple[float, float]) -> Rigid:
        """The transform about ``centre`` equal to the rigid matrix ``m``."""
        m = np.asarray(m, dtype=float)
        angle = float(np.rad2deg(np.arctan2(m[1, 0], m[0, 0])))
        c = np.asarray(centre, dtype=float)
        d = m[:2, 2] - (c - m[:2, :2] @ c)
        return Rigid(angle, float(d[0]), float(d[1]), (float(c[0]), float(c[1])))

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Map ``(N, 2)`` points ``(x, y)``."""
        p = np.atleast_2d(np.asarray(points, dtype=float))
        m = self.matrix()
        return p @ m[:2, :2].T + m[:2, 2]

    def inverse(self) -> Rigid:
        return Rigid.from_matrix(np.linalg.inv(self.matrix()), self.centre)

    def compose(self, other: Rigid) -> Rigid:
        """``self o other``: apply ``other`` first, then ``self``."""
        return Rigid.from_matrix(self.matrix() @ other.matrix(), self.centre)


def registration_from_jitter(jitters: list[Rigid], datum: int = _REGISTER.datum) -> list[Rigid]:
    """The registration transforms ``G_i = J_d o J_i^-1`` that undo simulator jitter."""
    jd = jitters[datum]
    return [jd.compose(j.inverse()) for j in jitters]


def warp_matrix_for_output(transform: Rigid, crop_x0: int = 0, crop_y0: int = 0) -> np.ndarray:
    """Inverse map for resampling: output pixel ``q`` (in the crop) reads photo pixel
    ``T^-1(q + crop_origin)``.  Returns the 3x3 matrix in ``(x, y)`` order."""
    shift = np.eye(3)
    shift[:2, 2] = [crop_x0, crop_y0]
    return np.linalg.inv(transform.matrix()) @ shift
