"""The model math of robofmu: the robots, the observers, the control laws, the integrators.

Plain functions over numpy arrays and floats, tested against the papers. Nothing here knows
FMI: the FMU sources (plant/, observer/, controller/) wrap these functions through the
authoring layer :mod:`robofmu.authoring`, and ``robofmu build`` packs into each FMU the modules
of this package that its source imports. So everything here imports only the standard
library and numpy (scipy only inside functions that never run in an FMU). Errors are
:class:`robomodels.errors.ModelError`.
"""
