"""Tests run in float64 with strict dtype promotion (as diffrax/equinox do)."""

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
