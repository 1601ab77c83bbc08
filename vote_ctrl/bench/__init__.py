"""Benchmarks (``vote-ctrl bench ...``): ratios measured side by side in one run, JSON output."""
