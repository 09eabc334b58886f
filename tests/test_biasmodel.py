"""Habib Eq. 8 design blocks against a rigorous local laser model, and Eq. 13 round trip."""
import numpy as np
import pytest

from lidarcal.biasmodel import PARAM_NAMES, correction, design_matrix, reconstruct
from lidarcal.trajectory import Geometry


def _rot(axis, a):
    c, s = np.cos(a), np.sin(a)
    if axis == 0:
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == 1:
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _rigorous(p, r, beta, k):
    """Ground offset from the firing point: lever arm + boresight-rotated, range/scale-biased beam
    in the local laser frame (u lateral-right, d along-track, up), mapped to ground (docs/conventions.md Section 1)."""
    dX, dY, dZ, dw, dphi, dk, dr, dS = p
    beam = (r + dr) * np.array([-np.sin((1 + dS) * beta), 0.0, -np.cos((1 + dS) * beta)])
    local = np.array([dX, dY, dZ]) + _rot(2, dk) @ _rot(1, dphi) @ _rot(0, dw) @ beam
    c, s = np.cos(k), np.sin(k)
    return np.array([c * local[0] - s * local[1], s * local[0] + c * local[1], local[2]])


@pytest.mark.parametrize("beta_deg,k_deg", [(-20, 0), (15, 37), (24, -130), (0, 90), (-7, 181)])
def test_design_matrix_is_the_derivative_of_the_rigorous_model(beta_deg, k_deg):
    r, beta, k = 1200.0, np.radians(beta_deg), np.radians(k_deg)
    x, z = -r * np.sin(beta), -r * np.cos(beta)
    A = design_matrix([x], [z], [k], [beta])[0]
    h = 1e-6
    for j in range(8):
        e = np.zeros(8)
        e[j] = h
        fd = (_rigorous(e, r, beta, k) - _rigorous(-e, r, beta, k)) / (2 * h)
        np.testing.assert_allclose(A[:, j], fd, atol=1e-5 * max(1.0, np.abs(fd).max()),
                                   err_msg=f"column {PARAM_NAMES[j]}")


def test_correction_equals_design_matrix_product_and_reconstruct_inverts():
    rng = np.random.default_rng(3)
    n = 500
    beta = rng.uniform(-0.45, 0.45, n)
    r = rng.uniform(500, 1500, n)
    g = Geometry(x=-r * np.sin(beta), z=-r * np.cos(beta), k=rng.uniform(-np.pi, np.pi, n), beta=beta,
                 range=r, firing=np.zeros((n, 3)))
    delta = np.array([0.03, -0.02, 0.05, -1.4e-4, -4.4e-4, 1.7e-5, 0.118, 1.04e-4])
    A = design_matrix(g.x, g.z, g.k, g.beta)
    np.testing.assert_allclose(correction(g, delta), A @ delta, atol=1e-12)
    true = rng.normal(size=(n, 3)) * 100
    np.testing.assert_allclose(reconstruct(true + A @ delta, g, delta), true, atol=1e-9)


def test_vertical_rows_have_no_lever_xy_or_pitch_or_heading():
    A = design_matrix([100.0], [-1000.0], [0.3], [np.arctan(-0.1)])[0]
    assert A[2, 0] == A[2, 1] == A[2, 3] == A[2, 5] == 0.0
    assert A[2, 2] == 1.0
