"""surrogate-hop: fast receding-horizon planning for a 2D point-mass hopper.

The data flows one way: exact map -> dataset -> surrogate -> planner -> run.
Submodules are imported lazily so that ``import surrogate_hop`` stays cheap.
"""
from importlib import import_module

from .errors import SurrogateHopError

__version__ = "0.1.0"
__all__ = ["SurrogateHopError", "__version__", "exact", "terrain", "dataset", "compare",
           "surrogate", "planner"]


def __getattr__(name):
    if name in ("exact", "terrain", "dataset", "surrogate", "planner", "plots", "compare"):
        return import_module(f".{name}", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
