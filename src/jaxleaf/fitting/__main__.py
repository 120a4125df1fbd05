"""``python -m jaxleaf.fitting --make-synthetic FIT.toml``: write a fit file's synthetic data."""

import sys

from .synthetic import main

sys.exit(main())
