"""Benchmarks that print ratios against the anchors in one run: ``python -m benches [--json]``."""
