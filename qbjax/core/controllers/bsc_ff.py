"""BSC with the desired attitude's derivatives along the model; see `qbjax.core.controllers.bsc`.

A module of its own only because the registry maps one name to one module.
"""

from qbjax.core.controllers.bsc import FF as CONTROLLER

__all__ = ["CONTROLLER"]
