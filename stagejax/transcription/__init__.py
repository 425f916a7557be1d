"""stagejax.transcription."""
