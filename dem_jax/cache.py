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
entry is JAX's business: it warns and compiles (and writes the entry anew).

Data entries (:func:`entry`, :func:`load`, :func:`store`): results that cost minutes to make and
are fixed by their arguments, the random packings (:func:`dem_jax.packing.make_packing`), in a
subfolder per kind (``packings/``). The key is hashed with a fingerprint of the installed
package's source, jax and numpy, so a code change never reuses an old result. A file is written
whole or not at all (a temporary file renamed); an unreadable one warns and is made again.

The cache is trusted code: keep it in a folder only you can write (JAX's own warning).
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import warnings
from pathlib import Path

import numpy as np

ENV = "DEM_JAX_CACHE_DIR"
MIN_COMPILE_S = 0.0  # programs compiling faster than this are not written
JAX_DEFAULT_MIN_COMPILE_S = 1.0  # JAX's own default: kept off a value the user set

_state: dict = {"done": False, "dir": None, "code": None, "warned": False}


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


def _code() -> str:
    """Fingerprint of the code a data entry depends on: every ``dem_jax`` source file, the jax
    and numpy versions and the backend (computed once per process)."""
    if _state["code"] is None:
        import jax

        h = hashlib.sha256(f"{jax.__version__} {np.__version__} {jax.default_backend()}".encode())
        for f in sorted(Path(__file__).parent.rglob("*.py")):
            h.update(f.relative_to(Path(__file__).parent).as_posix().encode())
            h.update(f.read_bytes())
        _state["code"] = h.hexdigest()
    return _state["code"]


def entry(kind: str, key) -> Path | None:
    """The file of the data entry of ``kind`` (a subfolder: ``"packings"``) for ``key`` (a
    value with a stable ``repr``), or None when :func:`enable` has not turned the cache on in
    this process (the library alone writes nothing)."""
    if _state["dir"] is None:
        return None
    digest = hashlib.sha256(repr((key, _code())).encode()).hexdigest()[:40]
    return _state["dir"] / kind / f"{digest}.npz"


def load(path: Path | None) -> tuple[dict, dict] | None:
    """The arrays and the JSON metadata stored at ``path`` by :func:`store`, or None (no such
    file; an unreadable one warns and counts as none)."""
    if path is None or not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files if k != "__meta__"}
            meta = json.loads(str(z["__meta__"]))
        return arrays, meta
    except Exception as e:  # any damage to the file: make the result again
        warnings.warn(
            f"cache entry {path} is unreadable ({type(e).__name__}: {e}); making it again",
            stacklevel=2,
        )
        return None


def _plain(x):
    """NumPy scalars as the Python numbers they hold (anything else is not JSON: TypeError)."""
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"{type(x).__name__} is not JSON-serialisable")


def store(path: Path | None, arrays: dict, meta: dict) -> None:
    """Write ``arrays`` (name -> NumPy array) and ``meta`` (JSON-able) to ``path``, whole or not
    at all; a folder that cannot be written warns once and the result is just not kept."""
    if path is None:
        return
    from dem_jax.output import atomic_path  # the one temporary-then-rename writer

    text = json.dumps(meta, default=_plain)  # a type JSON lacks is a bug: raises
    try:
        with atomic_path(path, ".npz") as tmp:
            np.savez(tmp, __meta__=np.asarray(text), **arrays)
    except OSError as e:
        if not _state["warned"]:
            _state["warned"] = True
            warnings.warn(
                f"cache entry not written: {path.parent} ({e}); results are made "
                "again in every process",
                stacklevel=2,
            )
