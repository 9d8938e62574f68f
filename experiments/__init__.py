"""The paper's experiments: `python -m experiments.<name>` from the repository root (see README.md)."""
