"""stagejax.sweeps."""
