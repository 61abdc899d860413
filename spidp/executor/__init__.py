"""The stochastic executor: a simulated "real robot" that runs a parsed program step by step,
independent of the shadow skills (docs/executor.md). The statement semantics
(``interpreter``) are shared by every world backend (``backend``); ``execute`` runs the
kinematic world (``kinematic``); ``motions.check_motions`` certifies every motion of a program
as the controller will run it."""
from .backend import WorldBackend
from .contact import DEFAULTS, World
from .core import Execution, ExecutorConfig, StatementRecord, execute, run_program

__all__ = ["DEFAULTS", "World", "Execution", "ExecutorConfig", "StatementRecord", "WorldBackend", "execute",
           "run_program"]
