"""The shipped configs, installed as the package ``dem_jax.configs`` (pyproject.toml maps this
folder there): read them with :func:`dem_jax.config.shipped` (``importlib.resources``)."""
