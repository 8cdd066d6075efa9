"""Foxglove view of a run: telemetry records as messages with Foxglove's standard schemas, written
to MCAP (`rockstep export`) or served live over WebSocket (`run --viz`, `[service] viz`).

Optional (the `viz` extra, foxglove-sdk): the robot's process imports this package only when the
live view is switched on, and `runtime.viz.convert` imports foxglove lazily at first use."""
