"""The fitting layer's one error: :class:`FitError`, raised for a fit that cannot be set up."""

from __future__ import annotations


class FitError(ValueError):
    """A fit cannot be set up. ``str(err)`` is one line ``<file>: <key>: <message>`` (file and
    key left out when unknown)."""

    def __init__(self, message: str, key: str | None = None, file=None):
        self.file = None if file is None else str(file)
        self.key = key
        self.message = message
        parts = [p for p in (self.file, key) if p]
        super().__init__(": ".join(parts + [message]))

    def located(self, file, key: str | None = None) -> FitError:
        """The same error, naming ``file`` (and ``key`` when it had none)."""
        return FitError(self.message, self.key or key, file)
