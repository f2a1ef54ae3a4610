"""dualmind-jax: the DualMind Enc-Dec Control Transformer in JAX/Flax (pure model code)."""
