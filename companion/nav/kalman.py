"""A linear Kalman filter: the predict and update steps the pose estimator uses, nothing else.

It replaces filterpy's ``KalmanFilter``, whose package requires matplotlib and scipy, neither of
which the rover's Pi needs. The arithmetic is filterpy's, operation for operation (the same
products in the same order, Joseph-form covariance update), so results are bit-identical:
``tests/test_kalman.py`` checks it against filterpy (a test dependency).
"""

from __future__ import annotations

import numpy as np


class KalmanFilter:
    """State ``x`` (column vector), covariance ``P``; default measurement model ``H``, ``R``."""

    def __init__(self, dim_x: int, dim_z: int) -> None:
        self.dim_x = dim_x
        self.dim_z = dim_z
        self.x = np.zeros((dim_x, 1))
        self.P = np.eye(dim_x)
        self.F = np.eye(dim_x)
        self.Q = np.eye(dim_x)
        self.H = np.zeros((dim_z, dim_x))
        self.R = np.eye(dim_z)
        self._identity = np.eye(dim_x)

    def predict(self, F: np.ndarray | None = None, Q: np.ndarray | None = None) -> None:
        """x = F x; P = F P F' + Q (``F``, ``Q`` default to the filter's own)."""
        f = self.F if F is None else F
        q = self.Q if Q is None else Q
        self.x = np.dot(f, self.x)
        self.P = np.dot(np.dot(f, self.P), f.T) + q

    def update(self, z: np.ndarray, R: np.ndarray | None = None, H: np.ndarray | None = None) -> None:
        """Fold in measurement ``z`` (a column of any size matching ``H``'s rows)."""
        r = self.R if R is None else R
        h = self.H if H is None else H
        y = z - np.dot(h, self.x)
        pht = np.dot(self.P, h.T)
        s = np.dot(h, pht) + r
        k = np.dot(pht, np.linalg.inv(s))
        self.x = self.x + np.dot(k, y)
        i_kh = self._identity - np.dot(k, h)
        self.P = np.dot(np.dot(i_kh, self.P), i_kh.T) + np.dot(np.dot(k, r), k.T)
