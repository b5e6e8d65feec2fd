"""bess-hil BESS management node: estimators, allocation, DBC codec and CAN I/O.

The pure math (``estimators``, ``allocation``, ``graph``) imports only numpy.
"""

__version__ = "0.1.0"
