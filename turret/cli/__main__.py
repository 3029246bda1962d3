"""``python -m turret.cli``: the ``turret`` command."""

from turret.cli import main

main()
