"""`rockstep export LOG --mcap OUT.mcap`: a telemetry log as an MCAP file for Foxglove."""
from __future__ import annotations

import argparse
import logging
from pathlib import Path

from runtime.commands import UsageError

log = logging.getLogger(__name__)


def register(sub) -> None:
    p = sub.add_parser("export", help="convert a telemetry log (crossing or service) to MCAP "
                                      "for Foxglove (the viz extra)")
    p.add_argument("log", metavar="LOG", help="telemetry log (its earlier rotated parts are "
                                              "read with it)")
    p.add_argument("--mcap", required=True, metavar="OUT", help="MCAP file to write (replaced)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    out = Path(args.mcap)
    if out.is_dir():
        raise UsageError(f"--mcap {out}: is a directory; name the MCAP file")
    if not out.parent.is_dir():
        raise UsageError(f"--mcap {out}: directory {out.parent} does not exist")
    import importlib.util
    if importlib.util.find_spec("foxglove") is None:
        raise UsageError("export needs foxglove-sdk: pip install 'rockstep[viz]'")
    from runtime.viz.export import export_mcap
    res = export_mcap(args.log, out, progress=log.info)
    for note in res["notes"]:
        print(f"note    {note}")
    if res["damaged"] or res["truncated"]:
        print(f"warning the log had {res['damaged']} damaged stretch(es)"
              f"{' and a torn end' if res['truncated'] else ''}: the intact records were exported")
    total = sum(res["messages"].values())
    print(f"export  {res['records']} records -> {total} messages on {len(res['messages'])} "
          f"channels: {out}")
    for topic, n in res["messages"].items():
        print(f"        {topic:<16} {n}")
    return 0
