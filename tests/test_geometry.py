"""mg_factor.geometry: the one K^-1 ray helper and the one look_at, against their definitions."""
from __future__ import annotations

import numpy as np

from mg_factor.geometry import look_at, pixel_rays
from mg_factor.types import project


def test_pixel_rays_invert_the_projection_with_skew():
    K = np.array([[310.0, 2.5, 161.3], [0.0, 305.0, 119.8], [0.0, 0.0, 1.0]])
    uv = np.random.default_rng(0).uniform([0, 0], [320, 240], (500, 2))
    r = pixel_rays(uv, K)
    assert np.allclose(r[:, 2], 1.0)
    assert np.allclose(r, (np.linalg.inv(K) @ np.c_[uv, np.ones(len(uv))].T).T, atol=1e-12)
    back, z = project(r * 0.7, K)
    assert np.allclose(back, uv, atol=1e-9) and np.allclose(z, 0.7)
    assert pixel_rays(uv.reshape(20, 25, 2), K).shape == (20, 25, 3)


def test_look_at_points_the_optical_axis_at_the_target_with_up_upright():
    c, target = np.array([0.4, -0.3, 0.5]), np.array([0.02, 0.01, 0.03])
    T = look_at(c, target)
    R = T[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0) and np.allclose(T[:3, 3], c)
    assert np.allclose(R[:, 2], (target - c) / np.linalg.norm(target - c))
    assert R[:, 1] @ np.array([0.0, 0.0, 1.0]) < 0 and abs(R[:, 0][2]) < 1e-12  # image y points down, x level
    # The target projects onto the principal point; roll turns the image about it.
    Tr = look_at(c, target, roll_rad=0.3)
    assert np.allclose(Tr[:3, 2], R[:, 2]) and np.isclose(Tr[:3, 0] @ R[:, 0], np.cos(0.3))
    # Straight down along 'up' still gives a rotation.
    Td = look_at((0.0, 0.0, 1.0), (0.0, 0.0, 0.0))
    assert np.allclose(Td[:3, :3].T @ Td[:3, :3], np.eye(3)) and np.allclose(Td[:3, 2], [0, 0, -1])
