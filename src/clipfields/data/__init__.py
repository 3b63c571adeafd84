"""Package data: checksums and sources of the sample scenes (no scene data is shipped)."""
