"""Component-major rotation kernels (body.so3) against scipy's Rotation."""
import numpy as np
from scipy.spatial.transform import Rotation

from body import so3


def random_rotvecs(n: int, seed: int = 0, max_angle: float = np.pi) -> np.ndarray:
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return axis * rng.uniform(0, max_angle, (n, 1))


def test_log_inverts_exp_at_every_angle_up_to_a_half_turn():
    v = random_rotvecs(2000)
    v[:5] *= 1e-9  # tiny angles: the Taylor branch
    v[5:10] = v[5:10] / np.linalg.norm(v[5:10], axis=1, keepdims=True) * (np.pi - 1e-5)  # near the half turn
    m = Rotation.from_rotvec(v).as_matrix()
    back = so3.from_component_major(so3.so3_log(so3.to_component_major(m)))
    assert np.allclose(Rotation.from_rotvec(back).as_matrix(), m, atol=1e-9)
    assert np.allclose(back[10:], v[10:], atol=1e-9)


def test_exp_matches_scipy():
    v = random_rotvecs(500, seed=1)
    m = so3.from_component_major(so3.so3_exp(np.ascontiguousarray(v.T)))
    assert np.allclose(m, Rotation.from_rotvec(v).as_matrix(), atol=1e-12)


def test_products_match_numpy_matmul():
    a = Rotation.random(300, random_state=2).as_matrix()
    b = Rotation.random(300, random_state=3).as_matrix()
    x = np.random.default_rng(4).normal(size=(300, 3))
    cm = so3.to_component_major
    assert np.allclose(so3.from_component_major(so3.matmul(cm(a), cm(b))), a @ b)
    assert np.allclose(so3.from_component_major(so3.tmatmul(cm(a), cm(b))), a.transpose(0, 2, 1) @ b)
    assert np.allclose(so3.from_component_major(so3.matvec(cm(a), np.ascontiguousarray(x.T))), np.einsum("nij,nj->ni", a, x))
    assert np.allclose(so3.from_component_major(so3.cross(np.ascontiguousarray(x.T), np.ascontiguousarray(x[::-1].T))),
                       np.cross(x, x[::-1]))


def test_slerp_runs_the_geodesic_at_constant_speed():
    a = Rotation.random(50, random_state=5)
    b = Rotation.random(50, random_state=6)
    cm = so3.to_component_major
    for alpha in (0.0, 0.25, 1.0):
        mid = so3.from_component_major(so3.slerp(cm(a.as_matrix()), cm(b.as_matrix()), np.full(50, alpha)))
        part = (a.inv() * Rotation.from_matrix(mid)).magnitude()
        assert np.allclose(part, alpha * (a.inv() * b).magnitude(), atol=1e-9)


def test_symmetric_inverse_inverts():
    rng = np.random.default_rng(7)
    g = rng.normal(size=(100, 3, 3))
    spd = g @ g.transpose(0, 2, 1) + 0.1 * np.eye(3)
    inv = so3.from_component_major(so3.inv3_sym(so3.to_component_major(spd)))
    assert np.allclose(inv @ spd, np.eye(3), atol=1e-8)
