"""Scenes: the scene file and the run driver.

- the scene file: ``scene`` (:class:`Scene`, :func:`load_scene`), ``schema`` (keys, value checks,
  ``--set``), ``resolve`` (validating a whole file), ``build`` (the initial tissue, the
  chemistry, checks against the tissue), ``toml_writer`` (the resolved scene as TOML);
- the run driver: ``runner`` (:func:`run`: scene -> :class:`Simulation` -> output directory,
  :func:`resume`), ``drive`` (the run loop), ``outputs`` (the files of a run directory),
  ``checkpoint`` (resume information), ``progress`` (the progress display).

``scene`` and ``runner`` re-export the names of the modules beside them. The public names are
re-exported by :mod:`jaxleaf`; this package imports nothing itself.
"""
