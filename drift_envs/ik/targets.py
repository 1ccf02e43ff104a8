"""What the inverse kinematics is asked to reach in one control step."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class IKTargets:
    """World-frame targets for both arms (rails included) at one control step.

    Attributes:
        tcp_pos: gripper tool centre point position (3,), metres.
        tcp_rot: gripper TCP orientation (3, 3), columns are the TCP axes in the world.
        camera_pos: optical centre of the arm camera (3,), metres.
        camera_rot: full camera orientation (3, 3) in MuJoCo's camera convention (looks
            along -z), or ``None``: then the camera looks at ``look_at`` with a level image.
        look_at: world point the optical axis should pass through, or ``None``: then the
            backend's look-at point on the gripper (``look_at_offset`` in the TCP frame,
            evaluated at the current solution) is used.
        opening: finger opening in metres; the fingers are not solved for, but their position
            matters for collision avoidance.
    """

    tcp_pos: np.ndarray
    tcp_rot: np.ndarray
    camera_pos: np.ndarray
    camera_rot: np.ndarray | None = None
    look_at: np.ndarray | None = None
    opening: float = 0.0
