"""The FMU authoring layer: what the model sources in plant/, observer/, controller/ build on.

:mod:`.robot_fmu` is the layer over pythonfmu (:class:`~.robot_fmu.RobotFmu`: units, vectors,
feedthrough dependencies, fail-loud errors, the study annotation); :mod:`.khelfi_fmu` and
:mod:`.vdc_fmu` are the FMU-side glue of the two papers' models. Everything here runs inside
the FMUs: ``robofmu build`` packs the modules an FMU imports (and only those) into it, so they
import only the standard library, numpy, pythonfmu, :mod:`robomodels` and each other -- never
the rest of :mod:`robofmu`. This file is packed too and stays empty.
"""
