import os
import shutil
import tempfile

import jax

# Tests run in float64 unless they test float32 (those pass explicit dtypes).
jax.config.update("jax_enable_x64", True)
# The user's persistent compilation cache (dem_jax.cache) is off here and in every subprocess
# the tests start (tests/test_cache.py turns it on in its own subprocesses): the suite never
# reads a cache left by an earlier run. In-process, the suite shares one fresh cache folder
# between its workers for its own lifetime, so a program that several tests build again
# (the same scene, new closures) is compiled once per run; the folder is removed at the end.
os.environ["DEM_JAX_CACHE_DIR"] = "off"
_OWNER = "DEM_JAX_TEST_CACHE" not in os.environ
if _OWNER:  # the controller (or a plain run): workers inherit the variable
    os.environ["DEM_JAX_TEST_CACHE"] = tempfile.mkdtemp(prefix="dem-jax-test-xla-")
jax.config.update("jax_compilation_cache_dir", os.environ["DEM_JAX_TEST_CACHE"])


def pytest_sessionfinish(session, exitstatus):
    if _OWNER:
        shutil.rmtree(os.environ["DEM_JAX_TEST_CACHE"], ignore_errors=True)
