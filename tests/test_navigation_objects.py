"""Looking at an object: the view ray ends where it enters the object's box, so the object's
own surface does not hide its centroid."""

from __future__ import annotations

import numpy as np
import pytest

from clipfields.errors import ClipFieldsError
from clipfields.navigation import box_entry, plan_look_at


def test_box_entry_is_where_the_segment_enters():
    lo, hi = np.array([0.0, 0.0, 0.0]), np.array([1.0, 1.0, 1.0])
    starts = np.array([[-1.0, 0.5, 0.5], [0.5, 0.5, 3.0], [0.5, 0.5, 0.5], [-1.0, -1.0, 0.5]])
    e = box_entry(starts, np.array([0.5, 0.5, 0.5]), lo, hi)
    np.testing.assert_allclose(e[0], [0.0, 0.5, 0.5])
    np.testing.assert_allclose(e[1], [0.5, 0.5, 1.0])
    np.testing.assert_allclose(e[2], [0.5, 0.5, 0.5])  # a start inside the box: itself
    np.testing.assert_allclose(e[3], [0.0, 0.0, 0.5])  # through the edge


def cube_on_a_floor():
    g = np.arange(0.0, 3.0, 0.02)
    x, y = np.meshgrid(g, g)
    floor = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], 1)
    s = np.arange(0.0, 0.401, 0.01)
    a, b = np.meshgrid(s, s)
    a, b = a.ravel(), b.ravel()
    faces = [np.stack([a, b, np.full_like(a, z)], 1) for z in (0.0, 0.4)]
    faces += [np.stack([a, np.full_like(a, y), b], 1) for y in (0.0, 0.4)]
    faces += [np.stack([np.full_like(a, x), a, b], 1) for x in (0.0, 0.4)]
    cube = np.concatenate(faces) + [1.3, 1.3, 0.0]
    return np.concatenate([floor, cube]), cube


def test_the_centroid_of_a_solid_object_is_seen_through_its_box():
    xyz, cube = cube_on_a_floor()
    c = cube.mean(0)
    opts = dict(up=[0, 0, 1], camera_height=1.3, robot_radius=0.1)
    with pytest.raises(ClipFieldsError, match="clear line of sight"):
        plan_look_at(xyz, c, **opts)  # its own faces hide the centroid
    goal = plan_look_at(xyz, c, box=(cube.min(0), cube.max(0)), **opts)
    assert goal["line_of_sight"] and 0.5 <= goal["distance"] <= 1.5
    np.testing.assert_allclose(goal["target"], c)
    assert goal["box"]["min"] == pytest.approx(cube.min(0).tolist())
    # the camera looks at the centroid: its optical axis passes through it
    T = np.array(goal["camera_pose"])
    d = c - T[:3, 3]
    np.testing.assert_allclose(T[:3, 2], d / np.linalg.norm(d), atol=1e-9)
