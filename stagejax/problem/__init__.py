"""stagejax.problem."""
