"""hullforge: the command line. The only module that sees all three packages (datagen, training, models)."""

__version__ = "0.1.0"
