"""`rockstep bench NAME`: benchmark commands, one module each in runtime.lab.benches."""
from __future__ import annotations

import importlib
import pkgutil

from runtime.lab import benches


def register(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks and evaluations (medians, ratios, success tables)")
    bsub = p.add_subparsers(dest="bench", metavar="NAME", required=True)
    for info in sorted(pkgutil.iter_modules(benches.__path__), key=lambda m: m.name):
        importlib.import_module(f"{benches.__name__}.{info.name}").register(bsub)
