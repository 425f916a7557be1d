"""stagejax.physics."""
