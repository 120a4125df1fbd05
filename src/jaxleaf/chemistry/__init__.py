"""The chemistry layer: ``solver``, the reaction-transport ODE of a tissue solved with diffrax
(:class:`Chemistry`, :func:`integrate`, :func:`solve_chemistry`). The models themselves are in
:mod:`jaxleaf.models`.

Imported only when a scene has chemistry (a mechanics-only run never loads diffrax); the public
names are re-exported lazily by :mod:`jaxleaf`; this package imports nothing itself.
"""
