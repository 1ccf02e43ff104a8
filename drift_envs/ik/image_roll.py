r"""The image roll of a camera and its gradient: the one formula both IK backends use to keep
the arm camera's image level.

For a camera frame with rotation :math:`R` (MuJoCo's camera convention: image x axis
:math:`x = R e_1`, image up axis :math:`y = R e_2`) and the world up vector :math:`u`, the roll
is

.. math:: \rho = \operatorname{atan2}(s, c), \quad s = x \cdot u, \quad c = y \cdot u.

It is zero exactly when the image is level and upright and :math:`\pm\pi` upside down, so
(unlike a constraint :math:`x \cdot u = 0`) driving it to zero has the upright image as its
only stable solution. Under a world-frame angular velocity :math:`\omega`, :math:`\dot x =
\omega \times x`, so :math:`\dot s = \omega \cdot (x \times u)`, :math:`\dot c = \omega \cdot
(y \times u)` and

.. math:: \dot\rho = g \cdot \omega, \quad g = \frac{c\,(x \times u) - s\,(y \times u)}
    {s^2 + c^2}.

Only a rotation about the gaze axis changes the roll (:math:`g` is the gaze axis when the
gaze is horizontal), so a roll task composes with a look-at task into a full camera
orientation. When the camera looks straight along :math:`u` (:math:`s^2 + c^2 \to 0`) the roll
is undefined. ``tests/envs/test_ik.py`` checks :math:`g` against finite differences.
"""

from __future__ import annotations

import numpy as np

from drift_envs.rotations import WORLD_UP, cross3

# Below this s^2 + c^2 (the camera within about 0.06 deg of looking straight up or down) the
# roll is treated as undefined and the level task switches itself off.
UNDEFINED_BELOW = 1e-6


def image_roll(rot: np.ndarray, up: np.ndarray = WORLD_UP) -> tuple[float, np.ndarray] | None:
    """The roll (rad) of the image of a camera with rotation ``rot`` (3, 3), and its gradient
    ``g`` (3,) with respect to a world-frame angular velocity (``d roll / dt = g . omega``);
    ``None`` when the camera looks along ``up`` (a unit vector) and the roll is undefined."""
    x_axis, y_axis = rot[:, 0], rot[:, 1]
    s, c = float(x_axis @ up), float(y_axis @ up)
    norm_sq = s * s + c * c
    if norm_sq < UNDEFINED_BELOW:
        return None
    gradient = (c * cross3(x_axis, up) - s * cross3(y_axis, up)) / norm_sq
    return float(np.arctan2(s, c)), gradient
