"""GraspNet-style grasp quality on exact meshes: graspnetAPI cross-check cases and first-principles cases.

Cross-check cases (measured with graspnetAPI's own ``eval_grasp`` on a 5 cm box, SDF 100^3, padding 5):
straight grasp across two opposite faces 0.2, tilted by 40 degrees 1.0, closing on empty space -1.
First principles: a jaw line at distance h from a sphere's centre (or a cylinder's axis) meets the surface
at the contact angle alpha = asin(h / r) on both sides, so the score is the smallest mu in
{0.2, ..., 1.2} with arctan(mu) >= alpha.
"""
from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from mg_factor.evaluation.grasp_quality import (GraspEvalConfig, ObjectSdf, SceneGraspEvaluator, grasp_score,
                                                precision_at_k)
from mg_factor.grasping.gripper import grasp_rows


def top_grasp(c, theta_deg=0.0, width=0.08, depth=0.025, score=0.9):
    """Approach straight down (x = -z), closing axis in the table plane at theta from world y; the jaws'
    fingertip line passes through c (t = c - depth x)."""
    th = np.deg2rad(theta_deg)
    x = np.array([0.0, 0.0, -1.0])
    y = np.array([-np.sin(th), np.cos(th), 0.0])
    R = np.stack([x, y, np.cross(x, y)], axis=1)
    return grasp_rows(score, width, depth, R, np.asarray(c, float) - depth * x, 1)


@pytest.fixture(scope="module")
def box_eval():
    box = o3d.geometry.TriangleMesh.create_box(0.05, 0.05, 0.05)
    box.translate((-0.025, -0.025, 0.0))
    return SceneGraspEvaluator([box])


def test_cross_check_cases_reproduce_graspnetapi(box_eval):
    assert box_eval.sdf(0).dims.tolist() == [100, 100, 100]
    assert np.isclose(box_eval.sdf(0).resolution, 0.05 / 90)
    centre = (0.0, 0.0, 0.025)
    assert box_eval.evaluate(top_grasp(centre))["scores"].tolist() == [0.2]
    assert box_eval.evaluate(top_grasp(centre, 40.0))["scores"].tolist() == [1.0]
    r = box_eval.evaluate(top_grasp((0.3, 0.0, 0.025)))
    assert r["scores"].tolist() == [-1.0] and r["empty"].tolist() == [True]


def test_box_tilt_sweep_follows_the_friction_cone(box_eval):
    # Tilt theta about the approach axis: the jaws meet the y faces at theta (up to 45 deg), the x faces
    # at 90 - theta beyond; score = smallest mu with arctan(mu) >= contact angle.
    for theta, expect in ((10, 0.2), (20, 0.4), (30, 0.6), (36, 0.8), (50, 1.0), (60, 0.6)):
        assert box_eval.evaluate(top_grasp((0, 0, 0.025), theta))["scores"].tolist() == [expect], theta


def test_sphere_contact_angle_from_chord_offset():
    r = 0.03
    sphere = o3d.geometry.TriangleMesh.create_sphere(r, 60)
    sphere.translate((0.0, 0.0, r))
    ev = SceneGraspEvaluator([sphere])
    assert ev.evaluate(top_grasp((0, 0, r), depth=0.04))["scores"].tolist() == [0.2]
    # alpha = asin(h / r) = 26.4 deg: between arctan(0.4) = 21.8 and arctan(0.6) = 31.0 -> 0.6
    h = r * np.sin(np.deg2rad(26.4))
    assert ev.evaluate(top_grasp((0, 0, r + h), depth=0.04))["scores"].tolist() == [0.6]
    # alpha = 55 deg > arctan(1.2) = 50.2: no force closure -> -1 (not a collision)
    h = r * np.sin(np.deg2rad(55))
    out = ev.evaluate(top_grasp((0, 0, r + h), depth=0.01))
    assert out["scores"].tolist() == [-1.0] and not out["collision"][0]


def test_cylinder_contact_angle_from_axis_offset():
    r, height = 0.025, 0.08
    cyl = o3d.geometry.TriangleMesh.create_cylinder(r, height, 128, 2)
    cyl.translate((0.0, 0.0, height / 2))
    ev = SceneGraspEvaluator([cyl])
    assert ev.evaluate(top_grasp((0, 0, 0.04), depth=0.04))["scores"].tolist() == [0.2]
    # offset along the gripper's height axis (world x): alpha = 41.8 deg in (38.7, 45.0) -> 1.0
    h = r * np.sin(np.deg2rad(41.8))
    assert ev.evaluate(top_grasp((h, 0, 0.04), depth=0.04))["scores"].tolist() == [1.0]


def test_collisions_with_object_and_table_score_minus_one(box_eval):
    # Fingers 4 cm apart inside a 5 cm box.
    r = box_eval.evaluate(top_grasp((0, 0, 0.025), width=0.04))
    assert r["scores"].tolist() == [-1.0] and r["collision"].tolist() == [True] and not r["empty"][0]
    # Approach along +x at 5 mm above the table: the fingers (height 2 cm) dip into GraspNet's table block.
    x, y = np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    R = np.stack([x, y, np.cross(x, y)], axis=1)
    c = np.array([0.0, 0.0, 0.005])
    g = grasp_rows(0.9, 0.08, 0.02, R, c - 0.02 * x, 1)
    assert box_eval.evaluate(g)["collision"].tolist() == [True]
    box = o3d.geometry.TriangleMesh.create_box(0.05, 0.05, 0.05)
    box.translate((-0.025, -0.025, 0.0))
    no_table = SceneGraspEvaluator([box], GraspEvalConfig(table=False)).evaluate(g)
    assert no_table["collision"].tolist() == [False] and no_table["scores"][0] == 0.2


def test_sdf_is_signed_and_trilinear():
    box = o3d.geometry.TriangleMesh.create_box(0.05, 0.05, 0.05)
    sdf = ObjectSdf(box, 100, 5)
    inside, outside = sdf.to_grid(np.array([[0.025, 0.025, 0.025]])), sdf.to_grid(np.array([[0.025, 0.025, 0.06]]))
    assert np.isclose(sdf(inside)[0], -0.025, atol=1e-4) and np.isclose(sdf(outside)[0], 0.01, atol=1e-4)
    # on the face the normal is the face's, outwards
    n = sdf.surface_normal(sdf.to_grid(np.array([0.025, 0.025, 0.05])))
    np.testing.assert_allclose(n, [0, 0, 1], atol=1e-6)


def test_precision_at_k_matches_graspnet_definition():
    s = np.array([0.2, -1.0, 1.0, 0.6])
    acc = precision_at_k(s, top_k=6)
    # mu = 0.2 column: successes [1, 1, 1, 1] -> 1/1, 1/2, 1/3, 1/4, then 1/5, 1/6 (short list over k)
    np.testing.assert_allclose(acc[:, 0], [1, 1 / 2, 1 / 3, 1 / 4, 1 / 5, 1 / 6])
    # mu = 1.2: cumulative successes 1, 1, 2, 3 then 3 / 5, 3 / 6
    np.testing.assert_allclose(acc[:, 5], [1, 1 / 2, 2 / 3, 3 / 4, 3 / 5, 3 / 6])
    assert precision_at_k(np.zeros(0), 3).sum() == 0


def test_selection_caps_ten_per_object_after_nms(box_eval):
    # 15 grasps 4 cm apart (no NMS suppression), all assigned to the one box -> 10 evaluated, best first.
    gs = np.concatenate([top_grasp((0.04 * k - 0.3, 0.0, 0.025), score=k / 20) for k in range(15)])
    g, obj = box_eval.select(gs)
    assert len(g) == 10 and np.all(obj == 0)
    np.testing.assert_allclose(g[:, 0], np.arange(14, 4, -1) / 20)
    # a duplicate 1 cm away and 10 degrees turned is suppressed
    two = np.concatenate([top_grasp((0, 0, 0.025)), top_grasp((0.01, 0, 0.025), 10.0, score=0.5)])
    assert len(box_eval.select(two)[0]) == 1


def test_grasp_score_ignores_collision_but_needs_contacts():
    box = o3d.geometry.TriangleMesh.create_box(0.05, 0.05, 0.05)
    sdf = ObjectSdf(box)
    g = top_grasp((0.025, 0.025, 0.025))[0]
    assert grasp_score(sdf, g) == 0.2
    far = top_grasp((0.5, 0.5, 0.025))[0]
    assert grasp_score(sdf, far) == -1.0
