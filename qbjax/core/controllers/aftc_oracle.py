"""AFTC told the true fault (the thesis' AFTC, §5.2.2); see `qbjax.core.controllers.aftc`.

A module of its own only because the registry maps one name to one module.
"""

from qbjax.core.controllers.aftc import ORACLE as CONTROLLER

__all__ = ["CONTROLLER"]
