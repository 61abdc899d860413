"""The stochastic executor: a simulated "real robot" that runs a parsed program step by step,
independent of the shadow skills (docs/executor.md)."""
from .contact import DEFAULTS, World
from .core import Execution, ExecutorConfig, StatementRecord, execute

__all__ = ["DEFAULTS", "World", "Execution", "ExecutorConfig", "StatementRecord", "execute"]
