"""Sweeps: many independent runs, each one task, on a local process pool or a Ray cluster.

A task is named by `module:function` and carries its whole input (JSON: the run's configuration
as TOML text and its labels); the function returns the run's summary (a JSON-able dict). Blobs
every task needs (a terrain library) travel once per worker: to each local worker at its start,
through Ray's object store on a cluster. Nothing else is read from the submitting machine.

With a report directory, each finished run is written at once to `runs/<id>.json` (atomically),
with the hash of its input; `resume` takes a run whose file holds the same hash instead of running
it again. A task whose worker dies, or whose function raises, is run once more, then reported as
failed with its error.
"""
from __future__ import annotations

import hashlib
import importlib
import json
import logging
import math
import os
import signal
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

log = logging.getLogger(__name__)

SWEEP_VERSION = 1
RUNS_DIR = "runs"
MAX_ATTEMPTS = 2            # a crashed task is retried once
# A task writes its worker's pid to DIR/<run id>.pid while it runs when this names a directory
# (an operator or a test may pre-empt one run by killing that process).
PID_DIR_ENV = "ROCKSTEP_SWEEP_PID_DIR"


class SweepError(RuntimeError):
    """The backend could not be started or joined (bad address, missing extra)."""


@dataclass(frozen=True)
class Task:
    run_id: str                 # file stem of the run's result, unique in the sweep
    fn: str                     # "module:function" called as fn(inputs, shared) on the worker
    inputs: dict                # JSON-able, the run's whole input
    labels: dict = field(default_factory=dict)   # merged into a failed run's row

    @property
    def digest(self) -> str:
        text = json.dumps({"v": SWEEP_VERSION, "fn": self.fn, "inputs": self.inputs},
                          sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()


@dataclass
class Outcome:
    rows: dict[str, dict]               # run id -> summary (a failed run: labels, error)
    executed: list[str]                 # run ids that ran in this invocation (done or failed)
    resumed: list[str]                  # run ids taken from their result files
    failed: list[str]                   # run ids that failed twice
    retried: list[str]                  # run ids that crashed once
    interrupted: bool = False


# -- the worker side ---------------------------------------------------------------------------------
def call_task(fn: str, run_id: str, inputs: dict, shared: dict) -> dict:
    """Run one task in this process (any backend's worker)."""
    mod_name, _, func = fn.partition(":")
    target = getattr(importlib.import_module(mod_name), func)
    pid_dir = os.environ.get(PID_DIR_ENV)
    pid_file = Path(pid_dir) / f"{run_id}.pid" if pid_dir else None
    if pid_file is not None:
        _atomic_write(pid_file, str(os.getpid()).encode())
    try:
        return target(inputs, shared)
    finally:
        if pid_file is not None:
            pid_file.unlink(missing_ok=True)


_WARMED: set[str] = set()


def warm_kernels_once(modules: tuple[str, ...] | None = None) -> None:
    """The numba kernels of `modules` (default: all) compiled, or loaded from the cache, before a
    task's work, by one process of a machine at a time: processes compiling them side by side
    raced for the cores (an onboard run's perception process missed its start timeout)."""
    import fcntl
    from runtime.warmup import KERNEL_MODULES, warm_all
    from sim_backend.rockgen import cache_root
    todo = tuple(m for m in (KERNEL_MODULES if modules is None else modules) if m not in _WARMED)
    if not todo:
        return
    lock = cache_root() / "warmup.lock"
    lock.parent.mkdir(parents=True, exist_ok=True)
    with open(lock, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            warm_all(todo)
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)
    _WARMED.update(todo)


def _pool_worker(conn, shared: dict) -> None:
    """A local pool process: tasks in, summaries or error texts out, until told to stop."""
    from firmware_iface.lifecycle import die_with_parent
    die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)      # Ctrl-C is the submitter's to handle
    logging.getLogger().setLevel(logging.WARNING)
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            return
        if msg is None:
            return
        fn, run_id, inputs = msg
        try:
            conn.send(("ok", call_task(fn, run_id, inputs, shared)))
        except Exception as e:
            conn.send(("error", f"{type(e).__name__}: {e}\n{traceback.format_exc(limit=8)}"))


def _ray_task(fn: str, run_id: str, inputs: dict, shared: dict) -> dict:
    logging.getLogger().setLevel(logging.WARNING)
    return call_task(fn, run_id, inputs, shared)


# -- backends ----------------------------------------------------------------------------------------
class InProcess:
    """One task at a time in this process (no isolation: a task that kills its process ends the
    sweep; the finished runs are in their files)."""

    name = "in-process"

    def __init__(self):
        self._queue: deque[Task] = deque()
        self._shared: dict = {}

    def start(self, shared: dict) -> None:
        self._shared = shared

    def capacity(self) -> int:
        return 1

    def submit(self, task: Task) -> None:
        self._queue.append(task)

    def running(self) -> int:
        return len(self._queue)

    def next_done(self) -> tuple[Task, dict | None, str | None]:
        task = self._queue[0]
        try:
            row = call_task(task.fn, task.run_id, task.inputs, self._shared)
        except Exception as e:
            return self._queue.popleft(), None, f"{type(e).__name__}: {e}\n{traceback.format_exc(limit=8)}"
        return self._queue.popleft(), row, None

    def close(self, cancel: bool = False) -> None:
        self._queue.clear()


class LocalPool:
    """`jobs` spawned processes on this machine; a dead one is replaced, and its task is known."""

    name = "local"

    def __init__(self, jobs: int):
        self.jobs = jobs
        self._workers: list[dict] = []
        self._shared: dict = {}

    def start(self, shared: dict) -> None:
        self._shared = shared

    def _spawn(self) -> dict:
        import multiprocessing as mp
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe()
        # not daemonic: an onboard run starts its own perception process
        p = ctx.Process(target=_pool_worker, args=(child, self._shared), daemon=False)
        p.start()
        child.close()
        w = {"proc": p, "conn": parent, "task": None}
        self._workers.append(w)
        return w

    def capacity(self) -> int:
        return self.jobs

    def submit(self, task: Task) -> None:
        idle = [w for w in self._workers if w["task"] is None]
        w = idle[0] if idle else self._spawn()
        w["conn"].send((task.fn, task.run_id, task.inputs))
        w["task"] = task

    def running(self) -> int:
        return sum(w["task"] is not None for w in self._workers)

    def next_done(self) -> tuple[Task, dict | None, str | None]:
        from multiprocessing.connection import wait
        busy = [w for w in self._workers if w["task"] is not None]
        waitables = {}
        for w in busy:
            waitables[w["conn"]] = w
            waitables[w["proc"].sentinel] = w
        while True:
            ready = wait(list(waitables), timeout=1.0)
            for r in ready:
                w = waitables[r]
                task = w["task"]
                if w["conn"].poll():
                    try:
                        status, payload = w["conn"].recv()
                    except (EOFError, OSError):
                        pass
                    else:
                        w["task"] = None
                        return (task, payload, None) if status == "ok" else (task, None, payload)
                if not w["proc"].is_alive():
                    w["proc"].join()
                    code = w["proc"].exitcode
                    self._workers.remove(w)
                    w["conn"].close()
                    why = (f"signal {-code} ({signal.Signals(-code).name})" if code is not None and code < 0
                           else f"exit code {code}")
                    return task, None, f"worker process {w['proc'].pid} died ({why})"

    def close(self, cancel: bool = False) -> None:
        for w in self._workers:
            if cancel and w["task"] is not None:
                w["proc"].terminate()
            else:
                try:
                    w["conn"].send(None)
                except (OSError, BrokenPipeError):
                    pass
        for w in self._workers:
            w["proc"].join(timeout=10)
            if w["proc"].is_alive():
                w["proc"].kill()
                w["proc"].join()
            w["conn"].close()
        self._workers = []


class RayBackend:
    """Tasks on a Ray cluster (`address`), or on a Ray instance started here for this sweep.

    At most one task per CPU the cluster has is in flight, so `running` is what runs, a node
    that joins mid-sweep gets work at the next finished run, and Ctrl-C has little to cancel."""

    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: int | None = None):
        self.address = address
        self.num_cpus = num_cpus
        self._started = False
        self._inflight: dict = {}
        self._cap = (0.0, 1)

    def start(self, shared: dict) -> None:
        try:
            import ray
        except ImportError:
            raise SweepError("--backend ray needs the cluster extra: pip install 'rockstep[cluster]'") from None
        self._ray = ray
        if not ray.is_initialized():
            if self.address and self.address != "auto":
                _probe(self.address)
            kw = dict(include_dashboard=False, logging_level=logging.WARNING,
                      configure_logging=True)
            try:
                if self.address:
                    ray.init(address=self.address, **kw)
                else:
                    ray.init(num_cpus=self.num_cpus, **kw)
            except (ConnectionError, RuntimeError, ValueError) as e:
                raise SweepError(f"--address {self.address}: cannot join the Ray cluster: {e}"
                                 if self.address else f"cannot start a local Ray instance: {e}") from None
            self._started = True
        self._remote = ray.remote(num_cpus=1, max_retries=0)(_ray_task)
        self._shared_ref = ray.put(shared)

    def capacity(self) -> int:
        t, n = self._cap
        if time.monotonic() - t > 2.0:
            n = max(1, int(self._ray.cluster_resources().get("CPU", 1)))
            self._cap = (time.monotonic(), n)
        return n

    def submit(self, task: Task) -> None:
        ref = self._remote.remote(task.fn, task.run_id, task.inputs, self._shared_ref)
        self._inflight[ref] = task

    def running(self) -> int:
        return len(self._inflight)

    def next_done(self) -> tuple[Task, dict | None, str | None]:
        ray = self._ray
        ready, _ = ray.wait(list(self._inflight), num_returns=1)
        ref = ready[0]
        task = self._inflight.pop(ref)
        try:
            return task, ray.get(ref), None
        except ray.exceptions.RayTaskError as e:
            cause = e.cause if getattr(e, "cause", None) is not None else e
            return task, None, f"{type(cause).__name__}: {cause}"
        except ray.exceptions.RayError as e:     # the worker or its node died
            return task, None, f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"

    def close(self, cancel: bool = False) -> None:
        ray = getattr(self, "_ray", None)
        if ray is None:
            return
        if cancel:
            for ref in self._inflight:
                try:
                    ray.cancel(ref, force=True)
                except Exception:     # already finished, or its node is gone
                    pass
        self._inflight = {}
        if self._started:
            ray.shutdown()
            self._started = False


def _probe(address: str, timeout_s: float = 5.0) -> None:
    """A clear error for a cluster address nobody answers at (ray.init would retry for minutes)."""
    import socket
    host, _, port = address.removeprefix("ray://").rpartition(":")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s):
            pass
    except ValueError:
        raise SweepError(f"--address {address!r}: expected HOST:PORT (the head's `ray start --head "
                         "--port`), or auto") from None
    except OSError as e:
        raise SweepError(f"--address {address}: no Ray head answers there ({e.strerror or e}); "
                         "start one with `ray start --head`") from None


# -- result files ------------------------------------------------------------------------------------
def _atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def result_path(report_dir: Path, run_id: str) -> Path:
    return Path(report_dir) / RUNS_DIR / f"{run_id}.json"


def read_result(report_dir: Path, task: Task) -> dict | None:
    """The finished run's record if its file holds this task's hash, else None."""
    p = result_path(report_dir, task.run_id)
    try:
        rec = json.loads(p.read_text())
    except (OSError, ValueError):
        return None
    if rec.get("hash") != task.digest or rec.get("status") != "done":
        return None
    return rec


def _write_result(report_dir: Path, task: Task, status: str, row: dict, attempts: int,
                  error: str | None) -> None:
    files = row.pop("_files", None) or {}
    for name, data in files.items():            # pictures a task returned
        _atomic_write(Path(report_dir) / name, data)
    rec = {"run_id": task.run_id, "hash": task.digest, "status": status, "attempts": attempts,
           "error": error, "finished_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
           "fn": task.fn, "inputs": task.inputs, "row": row}
    _atomic_write(result_path(report_dir, task.run_id),
                  (json.dumps(rec, indent=1, default=_json_default) + "\n").encode())


def _json_default(v):
    import numpy as np
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    raise TypeError(f"{type(v).__name__} is not JSON-able")


# -- the submitting side -----------------------------------------------------------------------------
def _fmt_s(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.0f} min" if s < 7200 else f"{s / 3600:.1f} h"


def run_sweep(tasks: list[Task], backend, *, shared: dict | None = None,
              report_dir: str | Path | None = None, resume: bool = False,
              describe: Callable[[dict], str] = lambda row: "",
              progress: Callable[[str], Any] = lambda m: print(m, flush=True)) -> Outcome:
    """Run every task (those already in report_dir with the same hash are taken as they are when
    resume is set); a progress line as each finishes; the rows by run id.

    KeyboardInterrupt stops the backend (running tasks are cancelled) and returns with
    `interrupted`; every run finished so far is in its result file."""
    ids = [t.run_id for t in tasks]
    if len(set(ids)) != len(ids):
        raise ValueError("run ids must be unique in a sweep")
    report = Path(report_dir) if report_dir is not None else None
    out = Outcome(rows={}, executed=[], resumed=[], failed=[], retried=[])
    todo: deque[tuple[Task, int]] = deque()
    for t in tasks:
        rec = read_result(report, t) if (resume and report is not None) else None
        if rec is not None:
            out.rows[t.run_id] = rec["row"]
            out.resumed.append(t.run_id)
        else:
            todo.append((t, 1))
    n_all = len(tasks)
    if out.resumed:
        progress(f"resume: {len(out.resumed)} of {n_all} runs already in {report / RUNS_DIR} "
                 f"with the same configuration; {len(todo)} to run")
    if not todo:
        return out
    attempts: dict[str, int] = {}
    t0 = time.perf_counter()
    done_here = 0
    closed = False
    try:
        backend.start(shared or {})
        while todo or backend.running():
            while todo and backend.running() < backend.capacity():
                task, k = todo.popleft()
                attempts[task.run_id] = k
                backend.submit(task)
            task, row, error = backend.next_done()
            k = attempts[task.run_id]
            if error is not None and k < MAX_ATTEMPTS:
                out.retried.append(task.run_id)
                progress(f"retry  {task.run_id}: {error.splitlines()[0]}; running it once more")
                todo.appendleft((task, k + 1))
                continue
            if error is not None:
                row = {**task.labels, "success": False, "reason": f"error: {error.splitlines()[0]}",
                       "error": error}
                out.failed.append(task.run_id)
            if report is not None:
                _write_result(report, task, "failed" if error else "done", row, k, error)
            row.pop("_files", None)
            out.rows[task.run_id] = row
            out.executed.append(task.run_id)
            done_here += 1
            finished = len(out.rows)
            elapsed = time.perf_counter() - t0
            left = n_all - finished
            eta = elapsed / done_here * left if left else 0.0
            line = "FAILED " + error.splitlines()[0] if error else describe(row)
            progress(f"[{finished:3d}/{n_all}] {line}  | {finished - len(out.failed)} done, "
                     f"{backend.running()} running, {len(out.failed)} failed, "
                     f"{_fmt_s(elapsed)} elapsed, ETA {_fmt_s(eta)}")
        backend.close()
        closed = True
    except KeyboardInterrupt:
        out.interrupted = True
        backend.close(cancel=True)
        closed = True
        where = f"; finished runs are in {report / RUNS_DIR} (rerun with --resume)" if report else ""
        progress(f"interrupted: {len(out.rows)} of {n_all} runs finished{where}")
    finally:
        if not closed:
            backend.close(cancel=True)
    return out
