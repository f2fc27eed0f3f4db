import jax

# Tests run in float64 unless they test float32 (those pass explicit dtypes).
jax.config.update("jax_enable_x64", True)
