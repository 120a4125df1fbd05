"""Parameter screens (``jaxleaf.screen``, ``jaxleaf screen``), one module per layer:

- ``spec``: the screen file (format in its docstring), :class:`ScreenSpec`, members and batches;
- ``metrics``: the built-in and user metrics of a final tissue;
- ``batch``: one batch of members run (here or on a Dask worker) into result rows;
- ``store``: the output directory (member rows, resume, ``results.csv``/``.parquet``);
- ``plot``: ``plot.png``;
- ``run``: the driver, :func:`screen` (resume, progress, batches here or on Dask);
- ``devices``: usable cores, XLA host devices, ``--scheduler local:N`` (no Dask, no JAX backend);
- ``workers``: the Dask client and pinned local workers;
- ``cli``: ``jaxleaf screen``.

The public names are re-exported by :mod:`jaxleaf`; this package imports nothing itself.
"""
