"""Scenes: ``scene``, the scene file (:class:`Scene`, :func:`load_scene`), and ``runner``, the run
driver (:func:`run`: scene -> :class:`Simulation` -> output directory, resuming a run).

The public names are re-exported by :mod:`jaxleaf`; this package imports nothing itself.
"""
