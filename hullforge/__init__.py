"""hullforge: the command line. The only module that sees all three packages (datagen, training, models)."""

from models import __version__

__all__ = ["__version__"]
