"""stagejax.scenarios."""
