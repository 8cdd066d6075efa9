"""Compile (or load from cache) every numba kernel before a control loop starts.

The registry is the tuple KERNEL_MODULES below: each entry names a module and its warm-up function
(`module` alone means `module:warmup`), which calls the module's kernels once on small inputs of
the dtypes the loop will use (numba compiles one specialisation per input type, so the dtypes
must match). A module that adds kernels adds its entry here; nothing else changes.
"""
from __future__ import annotations

import importlib
import logging
import sys
import time

log = logging.getLogger(__name__)

# Modules with numba kernels, each exposing warmup(). Keep in import order of cost (cheap first).
KERNEL_MODULES: tuple[str, ...] = (
    "control.kinematics:warm_kernels",     # the controllers' per-tick kernels: legs,
    "control.body",                        # ... the load split,
    "control.estimator",                   # ... the leg odometry
    "control.planner",                     # the footstep planner's candidate checks
    "perception.heightmap",                # clouds, NN index, ICP, fusion, line-of-sight bound
    "perception.fill_terrain",
    "perception.costmap",                  # the cost map of each frame's window
)


# What a controller's tick needs (the stand-up's, the crawl's), and the control stack's share of
# the registry: what a crawl needs before its first tick (the tick's and the planner's).
TICK_MODULES: tuple[str, ...] = KERNEL_MODULES[:3]
CONTROL_MODULES: tuple[str, ...] = KERNEL_MODULES[:4]


# The project's packages, whose module-level kernels `kernel_signatures` counts.
PACKAGES = ("control", "perception", "runtime", "sim_backend", "firmware_iface")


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


def kernel_signatures(packages: tuple[str, ...] = PACKAGES) -> dict[str, int]:
    """Compiled specialisations of every module-level numba kernel of the loaded project modules,
    by 'module.kernel'. A kernel called with a new input type (a non-contiguous slice, an int
    where the warm-up passed a float) gains one: numba compiled it then and there."""
    from numba.core.dispatcher import Dispatcher
    out: dict[str, int] = {}
    for name, mod in list(sys.modules.items()):
        if mod is None or name.partition(".")[0] not in packages:
            continue
        for attr, v in list(vars(mod).items()):
            if isinstance(v, Dispatcher) and v.__module__ == name:
                out[f"{name}.{attr}"] = len(v.signatures)
    return out


class JitWatch:
    """Kernels compiled since the warm-up (or the last check): each is a JIT in the loop.

    Made right after the warm-up; `check()` returns the names of the kernels that gained a
    specialisation since, and logs them. A compile takes 0.1–10 s: in the control loop it is a
    missed deadline, in the perception worker a frame that looks hung (and on a cold cache is
    killed before the compile can finish and be cached, again after every restart)."""

    def __init__(self, where: str = "loop", packages: tuple[str, ...] = PACKAGES):
        self.where, self.packages = where, packages
        self._seen = kernel_signatures(packages)
        self.compiled: list[str] = []

    def check(self) -> list[str]:
        now = kernel_signatures(self.packages)
        new = sorted(k for k, n in now.items() if n > self._seen.get(k, 0))
        self._seen = now
        if new:
            self.compiled.extend(new)
            log.warning("%s: numba compiled %s after the warm-up (a type the warm-up did not pass)",
                        self.where, ", ".join(new))
        return new
