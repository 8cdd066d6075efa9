"""Offline evaluation of perception: the mapping crawl of `rockstep map` and the Fill-Terrain
evaluation of `rockstep eval-terrain`. Only the command line imports it (tests/test_import_graph.py)."""
