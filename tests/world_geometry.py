"""Ground-truth geometry of the synthetic room's objects for the tests, computed from the object catalogue's shapes
(independently of the field, the VQ-FF and the scene's ray caster)."""

from __future__ import annotations

import numpy as np


def solid_distance(obj, p):
    """Distance of points p [N, 3] from the object's solid (0 inside), from its catalogue shape."""
    s = obj.spec.size
    if obj.spec.shape == "sphere":
        return np.maximum(0.0, np.linalg.norm(p - [obj.x, obj.y, s[0]], axis=1) - s[0])
    if obj.spec.shape == "box":
        q = np.abs(p - [obj.x, obj.y, s[2]]) - np.asarray(s)
        return np.linalg.norm(np.maximum(q, 0.0), axis=1)
    radial = np.maximum(0.0, np.hypot(p[:, 0] - obj.x, p[:, 1] - obj.y) - s[0])
    return np.hypot(radial, np.maximum(0.0, np.maximum(-p[:, 2], p[:, 2] - s[1])))
