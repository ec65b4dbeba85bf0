"""The agent-centric frame: origin at the target agent's centre now, +x along its heading.

Every feature is expressed in this frame, so the models see each sample the same way whatever the
agent's place and direction in the scene. `AgentFrame` maps both ways, so predictions made in the
frame can be put back into the scene (the closed loop needs that).
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np


def wrap_angle_rad(angle_rad: np.ndarray | float) -> np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(angle_rad) + np.pi) % (2.0 * np.pi) - np.pi


@dataclasses.dataclass(frozen=True)
class AgentFrame:
    """A rigid transform from the scene frame into an agent's frame.

    Attributes:
      origin_xy_m: (2,) the agent's centre in the scene frame.
      heading_rad: the agent's heading in the scene frame (becomes +x).
    """

    origin_xy_m: tuple[float, float]
    heading_rad: float

    @staticmethod
    def of(x_m: float, y_m: float, heading_rad: float) -> AgentFrame:
        return AgentFrame((float(x_m), float(y_m)), float(heading_rad))

    @functools.cached_property
    def rotation(self) -> np.ndarray:
        """(2, 2) R such that local = (scene - origin) @ R, i.e. rotation by -heading (computed once, read-only)."""
        c, s = np.cos(self.heading_rad), np.sin(self.heading_rad)
        rotation = np.array([[c, -s], [s, c]])
        rotation.flags.writeable = False
        return rotation

    @functools.cached_property
    def _origin(self) -> np.ndarray:
        origin = np.asarray(self.origin_xy_m)
        origin.flags.writeable = False
        return origin

    def points_to_local(self, xy_m: np.ndarray) -> np.ndarray:
        """(..., 2) scene-frame points -> (..., 2) agent-frame points."""
        return (np.asarray(xy_m, np.float64) - self._origin) @ self.rotation

    def vectors_to_local(self, v: np.ndarray) -> np.ndarray:
        """(..., 2) free vectors (velocities, displacements): rotation only."""
        return np.asarray(v, np.float64) @ self.rotation

    def headings_to_local(self, heading_rad: np.ndarray) -> np.ndarray:
        """(...) scene headings -> agent-frame headings in [-pi, pi)."""
        return wrap_angle_rad(np.asarray(heading_rad, np.float64) - self.heading_rad)

    def points_to_scene(self, xy_m: np.ndarray) -> np.ndarray:
        """(..., 2) agent-frame points -> scene frame (inverse of `points_to_local`)."""
        return np.asarray(xy_m, np.float64) @ self.rotation.T + self._origin

    def headings_to_scene(self, heading_rad: np.ndarray) -> np.ndarray:
        return wrap_angle_rad(np.asarray(heading_rad, np.float64) + self.heading_rad)
