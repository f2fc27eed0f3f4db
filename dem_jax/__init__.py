"""dem-jax: a differentiable Discrete Element Method in JAX with multi-element creep contacts.

Python entry point: :func:`load` (docs/python_api.md). Like JAX, the library computes in
float32 unless ``jax.config.update("jax_enable_x64", True)`` is set first (the CLI runs in
float64 by default).
"""

__version__ = "0.1.0"


def load(config, overrides=()):
    """The ready-to-run scene of a config: a :class:`dem_jax.scenes.setup.Setup` with ``run()``
    (what ``dem-jax run`` computes) and ``curve(material)`` (differentiable compliance).

    config: a TOML path, a shipped config's name (``"lattice_creep"``: ``configs/NAME.toml``,
      package data, :func:`dem_jax.config.shipped`) or a config dict; overrides: ``--set``
      style ``"key.path=value"``.
    Raises :class:`dem_jax.config.ConfigError` naming the key for bad input.
    """
    from pathlib import Path

    from dem_jax import scenes
    from dem_jax.config import ConfigError, apply_overrides, load_toml, shipped

    if isinstance(config, dict):
        raw = config
    elif not Path(config).exists() and Path(config).suffix == "":
        raw = shipped(str(config))
    else:
        raw = load_toml(config)
    if isinstance(overrides, str):
        raise ConfigError(f"overrides must be a list of 'key=value' strings, got {overrides!r}")
    return scenes.build(scenes.resolve_config(apply_overrides(raw, list(overrides))))
