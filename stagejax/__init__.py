"""stagejax: JAX-native staging and trajectory optimization of multistage launch vehicles."""

import jax as _jax

_jax.config.update("jax_enable_x64", True)
