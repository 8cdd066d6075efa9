"""The lab: benchmarks (`benches/`, `rockstep bench NAME`), the latency suite, evaluation figures
and the ground-truth monitor of a simulated crossing. Only the command line imports it; nothing of
the robot's stack does (tests/test_import_graph.py)."""
