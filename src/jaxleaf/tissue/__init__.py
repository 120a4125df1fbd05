"""The tissue layer (host numpy and its padded device form), below every other layer:

- ``tissue``: :class:`Tissue`, cells as counter-clockwise rings of node indices, and the
  topology derived from them (half-edges, twins, outline, walls);
- ``construct``: the built-in starting tissues (one cell, rectangle, grid, hex, random);
- ``validate``: invariant checks of a Tissue;
- ``packing``: :class:`TissueState`, a Tissue packed into fixed-capacity padded arrays: the pair
  of :class:`Graph` (topology, colour tables) and :class:`Data` (positions, chemicals, ...)
  (:func:`pack`, :func:`unpack_into`, :class:`Capacity`);
- ``colouring``: the node conflict graph colouring that packing stores for the Metropolis sweeps.

The public names are re-exported by :mod:`jaxleaf`; this package imports nothing itself.
"""
