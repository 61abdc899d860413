"""Controller defaults every layer shares, defined once (the same for every UR model spidp ships)."""
from __future__ import annotations

#: rad: the start configuration when the config gives none (UR's usual home: arm up, tool down)
HOME_Q: tuple[float, ...] = (0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0)

#: URScript's movej defaults: ``a`` (rad/s^2) and ``v`` (rad/s) of the leading joint; the
#: MoveArm family's joint-space moves and the via-points of a planned motion take them too
MOVEJ_A, MOVEJ_V = 1.4, 1.05

#: the URScript IK function whose ``qnear`` seeds a target's branch
IK_FUNCTION = "get_inverse_kin"


def movej_defaults() -> tuple[float, float]:
    """URScript's movej ``a`` (rad/s^2) and ``v`` (rad/s) defaults."""
    return MOVEJ_A, MOVEJ_V
