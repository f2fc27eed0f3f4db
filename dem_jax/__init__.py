"""dem-jax: a differentiable Discrete Element Method in JAX with multi-element creep contacts."""

__version__ = "0.1.0"
