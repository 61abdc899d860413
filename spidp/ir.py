"""The plugin API for frontends (stable path): the program IR a ``parse`` function returns.
The implementation lives in ``spidp.lang.ir``."""
from spidp.lang.ir import *  # noqa: F401,F403
from spidp.lang.ir import __all__  # noqa: F401
