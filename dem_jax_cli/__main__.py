"""``python -m dem_jax_cli ...``: the same as ``dem-jax ...``."""

import sys

from dem_jax_cli.main import main

sys.exit(main())
