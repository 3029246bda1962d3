"""turret: TURRET (Transfer Using gRaph neuRal nETworks, AAAI 2024) on MuJoCo + Gymnasium.

``turret.make`` builds a robot's env (and ``import turret`` registers them with
Gymnasium: ``gymnasium.make("turret/Centipede-8-v0")``); ``turret.load``, ``turret.train``
and ``turret.transfer`` load, train and transfer policies (``turret.api``).
"""

from __future__ import annotations

import types
from typing import Any

__version__ = "0.1.0"

import turret.transfer as _transfer_package
from turret.envs.registry import list_robots, make, register_envs

register_envs()

#: Names of ``turret.api``, imported on first use (it imports torch).
_API = ("Agent", "Run", "load", "train")

__all__ = ["__version__", "list_robots", "make", "register_envs", "transfer", *_API]


def __getattr__(name: str) -> Any:
    if name in _API:
        from turret import api

        return getattr(api, name)
    raise AttributeError(f"module 'turret' has no attribute {name!r}")


class _TransferPackage(types.ModuleType):
    """``turret.transfer`` is the package of the transfer method and, called, the API's
    ``turret.api.transfer`` (a package and a function cannot share the name otherwise)."""

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        from turret.api import transfer

        return transfer(*args, **kwargs)


_transfer_package.__class__ = _TransferPackage
