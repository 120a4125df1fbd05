"""The chemistry layer: the reaction-transport ODE of a tissue solved with diffrax.

- ``solver``: the growth-loop stage :class:`Chemistry` (dilution by growth, one solve per step,
  failure diagnosis), and every name below re-exported (the historical import path);
- ``field``: the ODE's right-hand side (:class:`VectorField`, :func:`make_context`);
- ``ode``: the diffrax solve (:func:`solve_raw`, :class:`SolverConfig`) and the pure,
  differentiable API (:func:`integrate`, :func:`solve_chemistry`, :func:`rates`);
- ``errors``: :class:`ChemistryError`.

The models themselves are in :mod:`jaxleaf.models`. Imported only when a scene has chemistry (a
mechanics-only run never loads diffrax); the public names are re-exported lazily by
:mod:`jaxleaf`; this package imports nothing itself.
"""
