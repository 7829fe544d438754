"""The registry of controllers: every command, tuner and study asks it by name.

=========  ==========================================  =====  ======  ========  ========
name       what                                        certi  export  realtime  module
=========  ==========================================  =====  ======  ========  ========
ng-cmpc    the paper's NG-CMPC (eq. 30)                yes    yes     yes       dmpc
cmpc       the same with k = 0                         yes    yes     yes       dmpc
mpc        unconstrained Laguerre MPC                  no     no      no        dmpc
pi         PI with anti-windup (the paper's baseline)  no     no      no        pi
pfc-o      PFC with observer (the paper's baseline)    no     no      no        pfc_o
=========  ==========================================  =====  ======  ========  ========

The interface is :class:`ngmpc_jax.controllers.base.Controller`; adding one is a module
and a line below (docs/architecture.md).
"""

from __future__ import annotations

from .base import Controller, ControllerOutput
from .dmpc import DMPC
from .pfc_o import PFCO
from .pi import PI

__all__ = ["Controller", "ControllerOutput", "REGISTRY", "get", "names", "register"]

REGISTRY: dict[str, Controller] = {}


def register(controller: Controller) -> Controller:
    """Add ``controller`` under its name (a new name only) and return it."""
    if controller.name in REGISTRY:
        raise ValueError(f"a controller named {controller.name!r} is registered already")
    REGISTRY[controller.name] = controller
    return controller


for _c in (DMPC("ng-cmpc", "NG-CMPC", certifiable=True, exportable=True, realtime=True, variant="ng-cmpc"),
           DMPC("cmpc", "CMPC", certifiable=True, exportable=True, realtime=True, variant="cmpc"),
           DMPC("mpc", "MPC", variant="mpc"),
           PI("pi", "PI"),
           PFCO("pfc-o", "PFC-O")):
    register(_c)


def get(name: str) -> Controller:
    """The controller named ``name`` (``ConfigError`` listing the names otherwise)."""
    try:
        return REGISTRY[name]
    except KeyError:
        from ..config import ConfigError

        raise ConfigError(f"--controller must be one of {', '.join(REGISTRY)}, got {name!r}") from None


def names(**flags) -> list[str]:
    """Names of the registered controllers whose flags match, e.g. ``names(exportable=True)``."""
    return [n for n, c in REGISTRY.items() if all(getattr(c, k) == v for k, v in flags.items())]
