"""A telemetry log (crossing or service) as an MCAP file for Foxglove, off the robot's loop."""
from __future__ import annotations

import logging
import time
from pathlib import Path

from runtime.telemetry import read_run
from runtime.viz.convert import Converter, Publisher

log = logging.getLogger(__name__)


def export_mcap(log_path: str | Path, out_path: str | Path, progress=None,
                progress_every_s: float = 2.0) -> dict:
    """Write every record of the run that wrote `log_path` to `out_path` (overwritten); returns
    {"records", "messages": {topic: count}, "notes": [...], "damaged"}."""
    import foxglove

    run = read_run(log_path)
    ctx = foxglove.Context()
    writer = foxglove.open_mcap(str(out_path), allow_overwrite=True, context=ctx)
    pub = Publisher(ctx)
    conv = Converter(run.header)
    last = time.monotonic()
    try:
        for i, rec in enumerate(run.records):
            for topic, msg, ns in conv.convert(rec):
                pub.log(topic, msg, ns)
            if progress is not None and time.monotonic() - last >= progress_every_s:
                last = time.monotonic()
                progress(f"export: {i + 1}/{len(run.records)} records")
        for topic, msg, ns in conv.finish():
            pub.log(topic, msg, ns)
    finally:
        pub.close()
        writer.close()
    return {"records": len(run.records), "messages": dict(sorted(pub.counts.items())),
            "notes": sorted(conv.notes), "damaged": len(run.damaged), "truncated": run.truncated}
