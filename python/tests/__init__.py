"""Tests of psqd_env: `python -m unittest` in python/, or from the repository root
`python3 -m unittest discover -s python/tests -t python`."""
