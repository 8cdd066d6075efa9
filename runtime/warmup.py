"""Compile (or load from cache) every numba kernel before a control loop starts.

The registry is the tuple KERNEL_MODULES below: each entry names a module and its warm-up function
(`module` alone means `module:warmup`), which calls the module's kernels once on small inputs of
the dtypes the loop will use (numba compiles one specialisation per input type, so the dtypes
must match). A module that adds kernels adds its entry here; nothing else changes.
"""
from __future__ import annotations

import importlib
import logging
import time

log = logging.getLogger(__name__)

# Modules with numba kernels, each exposing warmup(). Keep in import order of cost (cheap first).
KERNEL_MODULES: tuple[str, ...] = (
    "control.kinematics:warm_kernels",     # the crawl's per-tick kernels
    "control.candidates",                  # the footstep planner's candidate checks
    "perception.heightmap",                # clouds, NN index, ICP, fusion, line-of-sight bound
    "perception.fill_terrain",
    "perception.costmap",                  # the cost map of each frame's window
)


class WarmupError(RuntimeError):
    """A registered kernel module failed to import or to compile: the loop would JIT mid-run."""


def warm_all(modules: tuple[str, ...] | None = None) -> dict[str, float]:
    """Import and warm each registered module; returns seconds per module (logged with the total)."""
    names = KERNEL_MODULES if modules is None else modules
    took: dict[str, float] = {}
    t0 = time.perf_counter()
    for name in names:
        t = time.perf_counter()
        mod_name, _, func = name.partition(":")
        try:
            module = importlib.import_module(mod_name)
            warm = getattr(module, func or "warmup")
        except (ImportError, AttributeError) as e:
            raise WarmupError(f"kernel module {name}: {e} (registered in runtime.warmup)") from e
        try:
            warm()
        except Exception as e:
            raise WarmupError(f"kernel module {name}: warmup() failed: {type(e).__name__}: {e}") from e
        took[name] = time.perf_counter() - t
        log.debug("warm-up: %s in %.3f s", name, took[name])
    total = time.perf_counter() - t0
    log.info("warm-up: %d kernel module(s) ready in %.3f s%s", len(names), total,
             "".join(f"; {n} {s:.3f} s" for n, s in took.items()))
    return took
