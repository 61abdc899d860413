"""spidp: optimize robot programs as a transpiler (SPI-DP).

A program is parsed into an IR whose literals know their source spans, its parameters are
optimized through a differentiable shadow program, and the optimized numbers are spliced back
into the original text.

The public API does what ``spidp-transpile`` does::

    import spidp
    job = spidp.load_job("prog.script", spidp.JobOptions(config="prog.toml"))
    result = job.optimize()
    result.write()            # the program, report, plots and 3D view, together

Plugin authors need ``spidp.hookimpl`` and the public modules ``spidp.skill``,
``spidp.signatures``, ``spidp.ir``, ``spidp.diagnostics``, ``spidp.robot``, ``spidp.motion``,
``spidp.objective`` and ``spidp.testing`` (docs/plugins.md, "The public API"). Names are
imported on first use, so ``import spidp`` stays fast.
"""
import importlib

from spidp.version import __version__

_LAZY = {
    "hookimpl": "spidp.plugins.hookspecs",   # the one name plugin authors need
    "load_job": "spidp.app.api", "LoadedJob": "spidp.app.api", "JobOptions": "spidp.app.job", "Job": "spidp.app.job",
    "JobResult": "spidp.app.result",
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'spidp' has no attribute {name!r}")
