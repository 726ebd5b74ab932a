"""Benchmarks: ``python -m bench NAME`` runs ``bench/NAME.py:main()`` and prints its figures as JSON."""
