"""Files and pictures:

- ``snapshot``: exact, resumable ``.npz`` snapshots; ``leafml``: VirtualLeaf's LeafML files;
- ``export``: VTK meshes and CSV tables; ``convert``: :func:`convert` and ``jaxleaf convert``;
- ``render``: pictures and movies; ``view``: ``jaxleaf view``'s HTML page (``view.html``);
- ``stats``: tissue statistics; ``atomic``: atomic file writes.

The public names are re-exported by :mod:`jaxleaf`; this package imports nothing itself.
"""
