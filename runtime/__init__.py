"""The onboard process: clocks, the fixed-rate loop, configuration, the CLI."""
