"""Settings of the MuJoCo judge: the simulator and controller (``MujocoConfig``) and the task keys
only it reads (``TASK_DEFAULTS``, overridable in the ``[task]`` table). Every number is listed
with its reason in docs/executor-mujoco.md."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spidp.lang.diagnostics import ConfigError

TASK_DEFAULTS = {
    "peg_diameter": 0.008,          # m, one peg for every hole (10/12/16 mm: clearance 1, 2, 4 mm)
    "peg_length": 0.04,             # m, from the TCP (its tip) back towards the flange
    "object_position": None,        # [x, y, z] base frame: the object stands upright there (its bottom centre)
    "object_position_sigma": 0.0005,  # m, in-plane std. dev. of that standing position per run
    "found_depth": 0.002,           # m below the first contact: the search has dropped into a hole
    "force_speed_limit": 0.1,       # m/s, speed limit of a force-controlled axis after first contact
    "stall_time": 0.5,              # s without 0.1 mm of progress ends an insertion ("stuck")
}


def task_value(task: dict, key: str):
    v = task.get(key)
    return TASK_DEFAULTS[key] if v is None else v


@dataclass
class MujocoConfig:
    timestep: float = 0.002          # s, physics step (4 per 8 ms control cycle)
    control_dt: float = 0.008        # s, UR controller cycle (125 Hz): setpoints and recording
    link_density: float = 390.0      # kg/m^3 of the collision spheres: the UR5's 17.0 kg moving mass
    tool_density: float = 1450.0     # kg/m^3 of the tool's shapes: a 2F-85's 0.925 kg over the preset's 6.4e-4 m^3
    armature: tuple[float, ...] = (0.2, 0.2, 0.1, 0.02, 0.02, 0.02)   # kg m^2, reflected rotor inertia
    kp: tuple[float, ...] = (6000.0, 6000.0, 3000.0, 600.0, 600.0, 600.0)  # Nm/rad, joint servo
    friction_torsion: float = 0.005  # m, torsional friction (x the sliding coefficient's normal force)
    friction_rolling: float = 0.0001  # m, rolling friction
    hole_sectors: int = 32           # convex sectors per hole wall
    voxel_pitch: float = 0.01        # m, boxes of a non-convex mesh that declares no holes
    object_mass: dict | None = None  # kg per task object (default OBJECT_MASS)

    def per_joint(self, values: tuple[float, ...], dof: int) -> np.ndarray:
        """``values`` for joints 0 .. dof-1 (an arm with more joints repeats the last value)."""
        return np.array([values[min(j, len(values) - 1)] for j in range(dof)], dtype=float)

    def substeps(self) -> int:
        n = round(self.control_dt / self.timestep)
        if n < 1 or abs(n * self.timestep - self.control_dt) > 1e-12:
            raise ConfigError(f"control_dt {self.control_dt} must be a multiple of the timestep {self.timestep}")
        return int(n)


OBJECT_MASS = {"peg": 0.016, "cup": 0.25, "wine_glass": 0.15}   # kg: steel peg 8x40 mm, mug, glass


def require_mujoco():
    """The mujoco module, or a clear error naming the extra that installs it."""
    try:
        import mujoco
    except ImportError:
        raise ConfigError("the MuJoCo executor needs the mujoco package",
                          notes=["install it with: pip install spidp[sim]"]) from None
    return mujoco
