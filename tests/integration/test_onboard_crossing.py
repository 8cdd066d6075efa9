"""The whole onboard system in lockstep: camera → worker → map → planner, and its failures."""
import gc
import os
import signal

import numpy as np
import pytest

from runtime import config
from runtime.commands.run import run_crossing


def onboard_cfg(goal_x_m=0.9, stereo="ideal", **over):
    # the loop's plumbing (capture, worker, maps, restarts, replay) is what these test: the
    # ideal-depth camera, except where a test says otherwise
    return config.override(config.load(None), perception__mode="onboard", sim__terrain="rocks",
                           sim__terrain_height_m=0.06, sim__terrain_seed=3, planner__goal_x_m=goal_x_m,
                           fill__library_terrains=3, camera__stereo=stereo, **over)


def reachable(root, limit=200_000):
    """Every object reachable from root through references (modules and classes excluded)."""
    import types
    seen, stack, out = set(), [root], []
    while stack and len(out) < limit:
        o = stack.pop()
        if id(o) in seen or isinstance(o, (types.ModuleType, type, types.FunctionType)):
            continue
        seen.add(id(o))
        out.append(o)
        stack.extend(gc.get_referents(o))
    return out


class IncrementalGridCheck:
    """A run hook: each new map's foothold grid updated from the previous one must be the full
    build's, bit for bit; with Fill-Terrain, and without (no-fill: the measured layer alone)."""

    def __init__(self):
        from control.footholds import FootholdWeights
        self.weights = {"fill": FootholdWeights(), "no-fill": FootholdWeights(ignore_missing=True)}
        self.grids = {}
        self.version = -1
        self.checked = 0

    def __call__(self, t_s, crawl, onboard):
        from control.footholds import MapSnapshot, foothold_grid
        snap = onboard.maps.latest()
        if snap.version == self.version:
            return
        self.version = snap.version
        maps = {"fill": snap, "no-fill": MapSnapshot(onboard.maps.measured, snap.cell_m, snap.origin_xy,
                                                     cost=snap.cost, version=snap.version)}
        for k, m in maps.items():
            full = foothold_grid(m, self.weights[k])
            if k in self.grids:       # updated from the previous update: the crawl's chain
                full, inc = foothold_grid(m, self.weights[k], previous=self.grids[k]), full
                for name in ("cost", "cost_relaxed", "heights", "heights_dilated"):
                    np.testing.assert_array_equal(getattr(full, name), getattr(inc, name), err_msg=name)
                for name in full.terms:
                    np.testing.assert_array_equal(full.terms[name], inc.terms[name], err_msg=name)
                self.checked += 1
            self.grids[k] = full


def test_short_onboard_crossing_on_a_6cm_board_then_replay_and_report(tmp_path, capsys):
    from runtime.commands.replay import load_session, replay
    from runtime.commands.report import write_report

    log = tmp_path / "telemetry.msgpack"
    grids = IncrementalGridCheck()
    # the default camera: a rendered pair, matched in the worker (and again in the replay)
    s = run_crossing(onboard_cfg(stereo="rendered"), log_path=log, figures_dir=tmp_path, hook=grids)
    c, p = s["crossing"], s["perception"]
    assert grids.checked >= 2 * p["frames"] - 2        # every map's grid, both ways
    assert c["success"], c["reason"]
    assert p["frames"] >= 10 and p["corrections"] >= 5 and p["worker_failures"] == 0
    # every kernel was compiled before the loop started, in both processes: a kernel compiled
    # mid-frame takes seconds on a cold cache, and a loaded machine then sees a hung worker
    assert s["loop"]["jit_compiled"] == [] and p["worker_jit_compiled"] == []
    assert p["map_rmse_measured_m"] < 0.004          # rendered stereo at 6 cm: a few mm
    assert c["final_position_error_m"] < 0.02
    # offline replay of the logged frames reproduces the run's poses and map exactly
    session = load_session(log)
    assert not session["truncated"] and len(session["frame"]) == p["frames"]
    r = replay(session)
    assert r["compared"] == p["frames"]
    assert r["pose_diff_max_m"] < 1e-9 and r["map_diff_max_m"] < 1e-9 and r["map_cells_differ"] == 0
    again = replay(session)
    np.testing.assert_array_equal(again["heights"], r["heights"])
    # the fill benchmark's log mode re-runs the worker's Fill-Terrain calls, here against the
    # same kernel loaded from its file, and both reproduce every logged fill
    import argparse

    import perception.fill_terrain
    from runtime.lab.benches.fill import _run_log
    capsys.readouterr()
    _run_log(argparse.Namespace(log=str(log), against=perception.fill_terrain.__file__, repeats=1))
    out = capsys.readouterr().out
    assert out.count("fills identical to the log's: True") == 2, out
    files = {f.name: f.stat().st_size for f in write_report(session, tmp_path / "report")}
    for name in ("loop_lateness.png", "loop_compute.png", "perception_stages.png",
                 "map_vs_truth.png", "path.png", "footholds.png"):
        assert files[name] > 5_000, (name, files.get(name))
    assert "success" in (tmp_path / "report" / "summary.md").read_text()
    assert (tmp_path / "map_vs_truth.png").stat().st_size > 5_000


def test_no_ground_truth_reaches_the_controller_and_the_render_process_changes_nothing():
    """With the camera in its own render process (which holds the world to read the true pose
    at each trigger), nothing of the truth is reachable from the controller; and lockstep runs
    with the render process and with the inline camera are identical."""
    from sim_backend.camera import SimStereoCamera
    from sim_backend.camera_proc import SimCameraProcess
    from sim_backend.terrain import Terrain
    from sim_backend.world import BasePose, SimWorld
    truth_types = (SimWorld, Terrain, BasePose, SimStereoCamera, SimCameraProcess)
    found = {}

    def hook(t_s, crawl, onboard):
        if t_s >= 8.0 and not found:
            objs = reachable(crawl)
            found["n"] = len(objs)
            found["truth"] = [type(o).__name__ for o in objs if isinstance(o, truth_types)]
            # the crawl reads the onboard map through the stack's gate (a stop closes it)
            found["map"] = (type(crawl.map_source).__name__, type(crawl.map_source.inner).__name__)
            found["capture"] = type(onboard.capture).__name__

    s_async = run_crossing(onboard_cfg(perception__capture="async"), duration_s=8.5, hook=hook)
    assert found["n"] > 100 and found["map"] == ("GatedMapSource", "OnboardMapSource")
    assert found["capture"] == "SimCameraProcess"
    assert found["truth"] == []
    s_inline = run_crossing(onboard_cfg(perception__capture="inline"), duration_s=8.5)
    assert s_inline["perception"]["capture"] == "InlineCapture"
    assert s_async["perception"]["frames"] == s_inline["perception"]["frames"] >= 3
    assert s_async["paths"] == s_inline["paths"]             # estimated and true, bit for bit


def test_killed_worker_robot_holds_worker_restarts_walking_resumes():
    events = {}

    def hook(t_s, crawl, onboard):
        if "kill_t" not in events and crawl.steps >= 4:
            events["kill_t"], events["steps_at_kill"] = t_s, crawl.steps
            os.kill(onboard.worker.pid, signal.SIGKILL)
        elif "kill_t" in events and "ready_t" not in events and onboard.maps.ready \
                and onboard.worker.restarts >= 1:
            events["ready_t"], events["steps_at_ready"] = t_s, crawl.steps
            events["max_steps_while_down"] = crawl.steps

    s = run_crossing(onboard_cfg(goal_x_m=0.6), hook=hook)
    p, c = s["perception"], s["crossing"]
    assert p["worker_failures"] == 1 and p["worker_restarts"] == 1
    assert events["ready_t"] > events["kill_t"]
    # while the map was gone the robot at most finished the step it was in, then held
    assert events["steps_at_ready"] - events["steps_at_kill"] <= 1
    assert c["steps"] > events["steps_at_ready"] + 2          # and walked on afterwards
    assert c["success"], c["reason"]
    assert s["safety"]["mode"] == "run"
