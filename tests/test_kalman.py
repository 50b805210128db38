"""companion.nav.kalman gives filterpy's KalmanFilter results bit for bit, on the estimator's shapes."""

from __future__ import annotations

import numpy as np
import pytest

from companion.nav.kalman import KalmanFilter

filterpy_kalman = pytest.importorskip("filterpy.kalman")


def _transition(dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    f = np.array([[1.0, 0, dt_s, 0], [0, 1.0, 0, dt_s], [0, 0, 1.0, 0], [0, 0, 0, 1.0]])
    qa = 0.5
    qp = 0.02 * dt_s + qa * dt_s**3 / 3.0
    qpv = qa * dt_s**2 / 2.0
    q = np.array([[qp, 0, qpv, 0], [0, qp, 0, qpv], [qpv, 0, qa * dt_s, 0], [0, qpv, 0, qa * dt_s]])
    return f, q


def test_predict_and_updates_of_every_size_match_filterpy_exactly() -> None:
    rng = np.random.default_rng(7)
    ours = KalmanFilter(dim_x=4, dim_z=4)
    theirs = filterpy_kalman.KalmanFilter(dim_x=4, dim_z=4)
    x0 = np.array([[3.0], [-2.0], [0.4], [0.1]])
    p0 = np.diag([4.0, 4.0, 0.01, 0.01])
    for kf in (ours, theirs):
        kf.x, kf.P = x0.copy(), p0.copy()
    for step in range(400):
        f, q = _transition(float(rng.uniform(0.05, 1.0)))
        ours.predict(F=f, Q=q)
        theirs.predict(F=f, Q=q)
        dim_z = (2, 4, 5)[step % 3]  # position; position and velocity; plus the sideways-velocity row
        h = np.zeros((dim_z, 4))
        h[:2, :2] = np.eye(2)
        if dim_z >= 4:
            h[2:4, 2:4] = np.eye(2)
        if dim_z == 5:
            psi = float(rng.uniform(0, 2 * np.pi))
            h[4] = [0.0, 0.0, -np.cos(psi), np.sin(psi)]
        z = rng.normal(0.0, 2.0, size=(dim_z, 1))
        r = np.diag(rng.uniform(0.01, 9.0, size=dim_z))
        ours.update(z, R=r, H=h)
        theirs.dim_z = dim_z
        theirs.update(z, R=r, H=h)
        assert np.array_equal(ours.x, theirs.x), step
        assert np.array_equal(ours.P, theirs.P), step
