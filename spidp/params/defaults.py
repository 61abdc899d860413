"""Controller defaults every layer shares, defined once."""
from __future__ import annotations

from spidp.params.signatures import default_table

#: rad: the start configuration when the config gives none (UR's usual home: arm up, tool down)
HOME_Q: tuple[float, ...] = (0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0)

#: the URScript IK function whose ``qnear`` seeds a target's branch
IK_FUNCTION = "get_inverse_kin"


def movej_defaults() -> tuple[float, float]:
    """URScript's movej ``a`` (rad/s^2) and ``v`` (rad/s) defaults, from the signature table."""
    sig = default_table().lookup("movej")
    return float(sig.slot("a").default), float(sig.slot("v").default)
