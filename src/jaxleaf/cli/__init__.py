"""The ``jaxleaf`` command line: ``main`` (the subcommands ``convert``, ``fit``, ``screen`` and
``view`` are plugged in from their layers by ``main.EXTERNAL``).

This package imports nothing itself.
"""
