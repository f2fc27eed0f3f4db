"""Persistent XLA compilation cache: a program compiled once is loaded, not compiled, by the
next process that builds the same scene.

Where: ``$DEM_JAX_CACHE_DIR`` if set (the value ``off`` disables the cache), else
``$XDG_CACHE_HOME/dem-jax/xla`` (``~/.cache/dem-jax/xla``). The CLI and the library's drivers
(:func:`dem_jax.driver.run_config`, the ensemble runner, the fits) call :func:`enable` before
they compile; a cache directory the user set in JAX's own config (``jax_compilation_cache_dir``)
is kept. Every program is written (``jax_persistent_cache_min_compile_time_secs`` is set to
:data:`MIN_COMPILE_S`, 0, where JAX's default is 1 s), the small eager ones of a scene's build
included; a value the user set (``JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS`` or JAX's config)
is kept.

A folder that cannot be created or written turns the cache off with one warning; a corrupt
entry is JAX's business: it warns and compiles (and writes the entry anew). The cache is
trusted code: keep it in a folder only you can write (JAX's own warning).
"""

from __future__ import annotations

import os
import tempfile
import warnings
from pathlib import Path

ENV = "DEM_JAX_CACHE_DIR"
MIN_COMPILE_S = 0.0  # programs compiling faster than this are not written
JAX_DEFAULT_MIN_COMPILE_S = 1.0  # JAX's own default: kept off a value the user set

_state: dict = {"done": False, "dir": None}


def default_dir() -> Path:
    """The per-user cache folder: ``$XDG_CACHE_HOME/dem-jax/xla`` or ``~/.cache/dem-jax/xla``."""
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "dem-jax" / "xla"


def cache_dir() -> Path | None:
    """The folder :func:`enable` would use, or None when ``$DEM_JAX_CACHE_DIR`` is ``off``."""
    value = os.environ.get(ENV, "").strip()
    if value.lower() == "off":
        return None
    return Path(value).expanduser() if value else default_dir()


def _writable(path: Path) -> str | None:
    """None if ``path`` is (made) a writable folder, else the reason."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".probe-"):
            pass
    except OSError as e:
        return f"{type(e).__name__}: {e.strerror or e}"
    return None


def _user_threshold(jax) -> bool:
    """Whether the user set JAX's minimum compile time for caching (environment or config)."""
    name = "jax_persistent_cache_min_compile_time_secs"
    return name.upper() in os.environ or getattr(jax.config, name) != JAX_DEFAULT_MIN_COMPILE_S


def enable() -> Path | None:
    """Turn the persistent cache on (once per process); return its folder or None (off).

    Idempotent; respects a ``jax_compilation_cache_dir`` already set by the user.
    """
    if _state["done"]:
        return _state["dir"]
    import jax

    _state["done"] = True
    user = jax.config.jax_compilation_cache_dir
    if user:
        _state["dir"] = Path(user)
        return _state["dir"]
    path = cache_dir()
    if path is None:
        return None
    why = _writable(path)
    if why is not None:
        warnings.warn(
            f"compilation cache off: {path} is not a writable folder ({why}); set {ENV} to "
            f"another folder or to 'off'",
            stacklevel=2,
        )
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    # Every program, not only those over JAX's 1 s default: a scene's build and a fit's setup
    # run ~50-100 small eager programs whose compiles add up to seconds in every process
    # (benchmarks/results/compile_times_cli.md); loading one from the cache takes milliseconds.
    if not _user_threshold(jax):
        jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_S)
    # A compile before this call has already decided "no cache" for the process: ask again.
    from jax.experimental.compilation_cache import compilation_cache

    compilation_cache.reset_cache()
    _state["dir"] = path
    return path
