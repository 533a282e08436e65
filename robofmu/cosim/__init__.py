"""The co-simulation core: FMI 2.0 Co-Simulation FMUs coupled at fixed communication steps
(a base step, and per instance a whole multiple of it).

It knows no model of this project by name: everything it needs comes from the scenario
(TOML data) and the FMUs' model descriptions.

* :mod:`.scenario`: TOML -> :class:`~.scenario.Scenario`, checked, with one-line errors;
* :mod:`.fmi_types`: the five FMI 2.0 types (values, bounds, the value bus, result columns);
* :mod:`.schedule`: the connection graph (feedthrough order, algebraic loops, stepping order);
* :mod:`.plan`: the call plan, a co-simulation algorithm as plain data;
* :mod:`.coupling`: the coupling algorithms (Jacobi, GaussSeidel, OncePerStep), each a plan;
* :mod:`.loops`: the executors of a plan (Python reference, C fast path);
* :mod:`.master`: the life cycle of a run (:func:`~.master.simulate`, :class:`~.master.RunFailed`);
* :mod:`.results`, :mod:`.compare`, :mod:`.atomic`, :mod:`.plotting`: result CSVs, their
  comparison, atomic writes, plots; :mod:`.parallel`: the one executor interface for many runs;
  :mod:`.lifetime`: signals, scratch folders and child processes (a run leaves nothing behind).
"""
