"""bess-hil bus simulator: plant, clock, runners, MCAP logging and the ``bess-hil`` command line."""

__version__ = "0.1.0"
