"""stagejax.nlp."""
