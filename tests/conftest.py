import os

import jax

# Tests run in float64 unless they test float32 (those pass explicit dtypes).
jax.config.update("jax_enable_x64", True)
# The suite measures the code, not a cache left by an earlier run: the persistent compilation
# cache (dem_jax.cache) is off here and in every subprocess the tests start; tests/test_cache.py
# turns it on in its own subprocesses.
os.environ["DEM_JAX_CACHE_DIR"] = "off"
