"""SMC with the desired attitude's derivatives along the model; see `qbjax.core.controllers.smc`.

A module of its own only because the registry maps one name to one module.
"""

from qbjax.core.controllers.smc import FF as CONTROLLER

__all__ = ["CONTROLLER"]
