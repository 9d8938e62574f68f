"""Test helpers: NumPy references, a toy environment, the two-device check run as a subprocess."""
