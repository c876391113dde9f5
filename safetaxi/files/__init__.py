"""File formats: what is read from and written to disk, one module each."""
