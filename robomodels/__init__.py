"""Numpy-only model code shared by every robofmu FMU and by the master's monolithic reference.

Everything in this package runs inside the FMUs (it is copied into each FMU's
``resources/`` by ``robofmu build``), so it imports only the standard library,
numpy and -- in :mod:`robomodels.fmi` only -- pythonfmu.
"""
