"""Parameter screens (``jaxleaf.screen``, ``jaxleaf screen``); being split into modules."""
