"""turret: TURRET (Transfer Using gRaph neuRal nETworks, AAAI 2024) on MuJoCo + Gymnasium."""

__version__ = "0.1.0"

from turret.envs.registry import list_robots, make, register_envs

register_envs()

__all__ = ["__version__", "list_robots", "make", "register_envs"]
