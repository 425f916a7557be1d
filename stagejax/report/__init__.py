"""stagejax.report."""
