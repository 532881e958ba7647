"""``csaot`` command line (typer): the commands live in ``training``, ``evaluation`` and ``tools``.

Each module registers its commands on the app when imported; the import order below is the order in which
``csaot --help`` lists them.
"""

# isort: off
from csaot_dist.cli import training  # noqa: F401
from csaot_dist.cli import evaluation  # noqa: F401
from csaot_dist.cli import tools  # noqa: F401

# isort: on
from csaot_dist.cli.common import app

__all__ = ["app"]
