"""What the gripper's finger pads touch, read from the simulator's contact list."""

from __future__ import annotations

from typing import TYPE_CHECKING

from drift_envs import scene

if TYPE_CHECKING:
    from drift_envs.mvs_env import MVSEnv


class PadContacts:
    """Which of the two finger pads of ``env``'s gripper touch a given geom."""

    def __init__(self, env: MVSEnv):
        self.env = env
        self.pads = frozenset(env.model.geom(name).id for name in scene.PAD_GEOMS)

    def touching(self, geom: int) -> set[int]:
        """The pad geoms in contact with ``geom`` now."""
        d = self.env.data
        pads = set()
        for g1, g2 in zip(d.contact.geom1[: d.ncon], d.contact.geom2[: d.ncon], strict=True):
            if g1 == geom and g2 in self.pads:
                pads.add(int(g2))
            elif g2 == geom and g1 in self.pads:
                pads.add(int(g1))
        return pads

    def both(self, geom: int) -> bool:
        """Both pads touch ``geom`` (it is held between the fingers)."""
        return len(self.touching(geom)) == 2
