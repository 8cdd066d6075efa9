"""Crossing sweeps on the local process pool and on a local 2-CPU Ray instance: identical
summaries, a killed worker's task retried, an interrupted sweep resumed.

The runs are short crossings (goal 15 cm past the start, 500 Hz physics, 250 Hz loop) so the
module stays within about a minute and a half; lockstep runs are deterministic at any rate."""
from __future__ import annotations

import json
import logging
import os
import signal
import threading
import time
from pathlib import Path

import pytest

from runtime import cli, config
from runtime.lab import sweep
from runtime.lab.benches import crossing

pytestmark = pytest.mark.slow

TINY = {"planner.goal_x_m": 0.15, "control.stand_s": 0.3, "sim.physics_hz": 500.0,
        "loop.rate_hz": 250.0}


def _tiny_cfg() -> config.Config:
    return config.override(config.load(), **{k.replace(".", "__"): v for k, v in TINY.items()})


def _deterministic(row: dict) -> dict:
    return {k: v for k, v in row.items() if k not in crossing.TIMING_KEYS}


def _descendants(pid: int) -> set[int]:
    parent = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            parent[int(d.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    out, todo = set(), [pid]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in parent.items() if pp == p]
        out.update(kids)
        todo += kids
    return out


def _ours(pids: set[int]) -> set[int]:
    """Leaves out multiprocessing's resource tracker: one per test process (the local pool's
    first spawn starts it), ending with the process."""
    def cmd(p):
        try:
            return Path(f"/proc/{p}/cmdline").read_bytes()
        except OSError:
            return b""
    return {p for p in pids if b"multiprocessing.resource_tracker" not in cmd(p)}


def _describe_pids(pids) -> list[str]:
    out = []
    for p in sorted(pids):
        try:
            state = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()[0]
            cmd = Path(f"/proc/{p}/cmdline").read_bytes().replace(b"\0", b" ")[:120].decode()
        except OSError:
            state, cmd = "?", "(gone)"
        out.append(f"{p} [{state}] {cmd}")
    return out


@pytest.fixture(scope="module")
def pid_dir(tmp_path_factory):
    """Runs write their worker's pid here (set before Ray starts, so its workers inherit it)."""
    d = tmp_path_factory.mktemp("pids")
    saved = os.environ.get(sweep.PID_DIR_ENV)
    os.environ[sweep.PID_DIR_ENV] = str(d)
    yield d
    if saved is None:
        os.environ.pop(sweep.PID_DIR_ENV, None)
    else:
        os.environ[sweep.PID_DIR_ENV] = saved


@pytest.fixture(scope="module")
def ray_instance(pid_dir):
    """One local 2-CPU Ray instance for the module; nothing of it is left running after."""
    ray = pytest.importorskip("ray")
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    before = _descendants(os.getpid())
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             logging_level=logging.ERROR)
    yield ray
    ray.shutdown()
    deadline = time.monotonic() + 20
    while (left := _ours(_descendants(os.getpid()) - before)) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not left, f"processes left after ray.shutdown(): {_describe_pids(left)}"


def _bench(tmp: Path, name: str, *extra: str) -> list[dict]:
    sets = [a for k, v in TINY.items() for a in ("--set", f"{k}={v}")]
    rc = cli.main(["bench", "crossing", "--heights", "0,0.03", "--seeds", "2", "--perception", "oracle",
                   "--report", str(tmp / name), *sets, *extra])
    assert rc == 0
    return json.loads((tmp / name / "crossing.json").read_text())


@pytest.fixture(scope="module")
def local_rows(tmp_path_factory, pid_dir):
    return _bench(tmp_path_factory.mktemp("local"), "r", "--backend", "local", "--jobs", "2")


def test_ray_and_the_local_pool_give_identical_summaries(ray_instance, local_rows, tmp_path, capsys):
    rows = _bench(tmp_path, "r", "--backend", "ray")
    printed = capsys.readouterr().out
    assert "on Ray" in printed and "4 done, 0 running, 0 failed" in printed
    assert len(rows) == len(local_rows) == 4
    assert [(r["height_m"], r["seed"]) for r in rows] == [(0.0, 0), (0.0, 1), (0.03, 0), (0.03, 1)]
    assert all(r["success"] for r in rows), [r["reason"] for r in rows]
    # every field but the wall-clock timings, to the last bit
    assert [_deterministic(r) for r in rows] == [_deterministic(r) for r in local_rows]
    assert len(list((tmp_path / "r" / "runs").glob("*.json"))) == 4


class _Killer(threading.Thread):
    """SIGKILLs the worker running `run_id` once, `after_s` after its run started."""

    def __init__(self, pid_dir: Path, run_id: str, after_s: float = 1.0):
        super().__init__(daemon=True)
        self.pid_file = pid_dir / f"{run_id}.pid"
        self.after_s = after_s
        self.killed: int | None = None
        self.stop = threading.Event()

    def run(self):
        while not self.stop.is_set():
            if self.pid_file.is_file():
                pid = int(self.pid_file.read_text())
                if not self.stop.wait(self.after_s) and self.pid_file.is_file():
                    os.kill(pid, signal.SIGKILL)
                    self.killed = pid
                return
            time.sleep(0.05)


@pytest.mark.parametrize("backend", ["local", "ray"])
def test_a_killed_worker_s_task_is_retried_and_the_table_completes(backend, request, pid_dir,
                                                                   local_rows, tmp_path):
    if backend == "ray":
        request.getfixturevalue("ray_instance")
    cfg = _tiny_cfg()
    # the config's camera, as the bench that made local_rows took it (oracle runs ignore it)
    tasks = crossing.make_tasks(cfg, ["oracle"], [cfg.camera.stereo], [0.0], [0, 1], "paper", [])
    victim = tasks[1].run_id
    killer = _Killer(pid_dir, victim)
    killer.start()
    lines = []
    be = sweep.LocalPool(2) if backend == "local" else sweep.RayBackend()
    out = sweep.run_sweep(tasks, be, report_dir=tmp_path, describe=crossing._describe,
                          progress=lines.append)
    killer.stop.set()
    assert killer.killed is not None, "the run ended before it could be killed"
    assert out.retried == [victim] and out.failed == [] and not out.interrupted
    assert any(line.startswith(f"retry  {victim}") for line in lines)
    assert sorted(out.rows) == sorted(t.run_id for t in tasks)
    rec = json.loads(sweep.result_path(tmp_path, victim).read_text())
    assert rec["status"] == "done" and rec["attempts"] == 2
    # the second attempt is the same deterministic run as the undisturbed one
    ref = next(r for r in local_rows if r["height_m"] == 0.0 and r["seed"] == 1)
    assert _deterministic(out.rows[victim]) == _deterministic(ref)


def test_a_task_that_crashes_twice_is_reported_failed_with_its_error(tmp_path):
    tasks = [sweep.Task("bad", "runtime.lab.sweep:no_such_function", {}, {"seed": 7})]
    lines = []
    out = sweep.run_sweep(tasks, sweep.LocalPool(1), report_dir=tmp_path, progress=lines.append)
    assert out.failed == ["bad"] and out.retried == ["bad"]
    assert "AttributeError" in out.rows["bad"]["reason"] and out.rows["bad"]["seed"] == 7
    rec = json.loads(sweep.result_path(tmp_path, "bad").read_text())
    assert rec["status"] == "failed" and rec["attempts"] == 2 and "no_such_function" in rec["error"]
    assert "0 done, 0 running, 1 failed" in lines[-1]


def test_an_interrupted_sweep_resumes_with_only_the_unfinished_runs(pid_dir, tmp_path):
    cfg = _tiny_cfg()
    tasks = crossing.make_tasks(cfg, ["oracle"], ["ideal"], [0.0], [0, 1, 2], "paper", [])
    runs = tmp_path / sweep.RUNS_DIR

    def interrupt_after_first():      # Ctrl-C as the first result file lands
        while not (runs.is_dir() and any(runs.glob("*.json"))):
            time.sleep(0.02)
        os.kill(os.getpid(), signal.SIGINT)

    # a process started in the background inherits SIGINT ignored; a terminal's Ctrl-C is not
    saved = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        threading.Thread(target=interrupt_after_first, daemon=True).start()
        before = _descendants(os.getpid())
        first = sweep.run_sweep(tasks, sweep.LocalPool(1), report_dir=tmp_path, progress=lambda m: None)
    finally:
        signal.signal(signal.SIGINT, saved)
    assert first.interrupted and len(first.executed) == 1
    files = sorted(runs.glob("*.json"))
    assert [f.stem for f in files] == first.executed
    done = json.loads(files[0].read_text())         # readable, complete
    assert done["status"] == "done" and done["row"]["success"]
    assert not _ours(_descendants(os.getpid()) - before), "a pool worker outlived the interrupt"
    mtime = files[0].stat().st_mtime_ns

    lines = []
    second = sweep.run_sweep(tasks, sweep.LocalPool(2), report_dir=tmp_path, resume=True,
                             describe=crossing._describe, progress=lines.append)
    assert not second.interrupted and second.resumed == first.executed
    assert sorted(second.executed) == sorted(set(t.run_id for t in tasks) - set(first.executed))
    assert lines[0].startswith("resume: 1 of 3 runs already in")
    assert files[0].stat().st_mtime_ns == mtime
    assert sorted(second.rows) == sorted(t.run_id for t in tasks)

    # a changed configuration is a different run: its old result is not taken
    changed = crossing.make_tasks(config.override(cfg, planner__stability_margin_m=0.021), ["oracle"],
                                  ["ideal"], [0.0], [0, 1, 2], "paper", [])
    assert [t.run_id for t in changed] == [t.run_id for t in tasks]
    assert all(sweep.read_result(tmp_path, t) is None for t in changed)
    assert all(sweep.read_result(tmp_path, t) is not None for t in tasks)


def test_grid_points_are_runs_and_bad_grid_keys_are_named():
    cfg = _tiny_cfg()
    grid = crossing.parse_grid(["planner.stability_margin_m=0.015,0.02", "gait.body_height_m=0.12"], cfg)
    assert grid == [("planner.stability_margin_m", [0.015, 0.02]), ("gait.body_height_m", [0.12])]
    tasks = crossing.make_tasks(cfg, ["oracle"], ["ideal"], [0.0, 0.03], [0], "paper", grid)
    assert len(tasks) == 4 and len({t.digest for t in tasks}) == 4
    import tomllib
    margins = sorted(tomllib.loads(t.inputs["config"])["planner"]["stability_margin_m"] for t in tasks)
    assert margins == [0.015, 0.015, 0.02, 0.02]
    assert tasks[0].labels["grid"] == {"planner.stability_margin_m": 0.015, "gait.body_height_m": 0.12}
    for bad, word in (("planner.stability_margin_m=0.5", "stability_margin_m"),
                      ("planner.nope=1", "nope"), ("nosection.x=1", "nosection"),
                      ("sim.terrain_seed=1,2", "already swept"), ("planner.goal_x_m", "expected")):
        with pytest.raises(config.ConfigError, match=word):
            crossing.parse_grid([bad], cfg)
