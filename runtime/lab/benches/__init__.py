"""Benchmarks of `rockstep bench NAME`: every module here defines register(subparsers).

Benchmarks print medians and ratios measured side by side in one run; they assert nothing.
"""
