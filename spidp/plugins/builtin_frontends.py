"""The frontends that ship with spidp, registered through the same hook as any plugin."""
from __future__ import annotations

from spidp.frontends import skillcode, urscript
from spidp.plugins.hookspecs import RegisterFrontend, hookimpl


@hookimpl
def spidp_register_frontends(register: RegisterFrontend) -> None:
    """Register URScript and the skill pseudocode language."""
    register("urscript", urscript.parse, urscript.EXTENSIONS,
             "Universal Robots URScript (PolyScope exports and hand-written scripts)")
    register("skillcode", skillcode.parse, skillcode.EXTENSIONS,
             "spidp skill pseudocode")
