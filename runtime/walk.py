"""The service's walking behaviour ([service] behaviour = "walk"): stand up, crawl to [planner]
goal_x_m with the perception worker in the loop, hold there; on a stop request finish the step
in progress, settle loaded on four feet, then sit down (the service then goes limp).

The stop works the way a perception-worker failure does: the crawl's map source reports no map,
so the crawl starts no new step, finishes the one it is in and holds on four feet.
"""
from __future__ import annotations

import logging

import numpy as np

from runtime.assembly import GatedMapSource
from runtime.config import Config, ConfigError

log = logging.getLogger(__name__)


def check_config(cfg: Config, simulated: bool) -> None:
    """What walking needs, as configuration errors naming the key."""
    mode = cfg.perception.mode
    if mode == "off":
        raise ConfigError("[service] behaviour: 'walk' needs a map: set [perception] mode to "
                          "onboard, no-fill or (simulation only) oracle")
    if mode == "oracle" and not simulated:
        raise ConfigError("[perception] mode: 'oracle' is the true map of the simulator; the robot "
                          "walks with onboard or no-fill")
    if mode in ("onboard", "no-fill"):
        need = "sim" if simulated else "opencv"
        if cfg.camera.kind != need:
            raise ConfigError(f"[camera] kind: walking with {mode} perception on the "
                              f"{'simulated' if simulated else 'real'} robot needs the {need!r} "
                              f"stereo camera, got {cfg.camera.kind!r}")
        if not simulated:
            from runtime.app import check_camera
            check_camera(cfg)
    if mode == "onboard" and not simulated and not cfg.fill.library_path:
        raise ConfigError("[fill] library_path: onboard perception on the robot needs a built "
                          "Fill-Terrain library: `rockstep terrain library --out FILE`, then name "
                          "FILE here")
    if mode == "onboard" and cfg.fill.library_path:
        from runtime.assembly import check_library
        check_library(cfg)


class WalkThenSit:
    """Controller: the crawl; after `request_sit()` the crawl until it stands settled (loaded on
    four feet and held, or stopped), then a sit-down from the feet it left, keeping their
    footprint. Standing up, it sits down at once, like the stand-up."""

    def __init__(self, crawl, gate: GatedMapSource, sit):
        self.crawl = crawl
        self.gate = gate
        self.sit = sit                     # a StandUp, used for its sit-down only
        self._sit_requested = False
        self._sitting = False
        self._last_q: np.ndarray | None = None
        self.done = False
        self.stop_phase = ""               # the crawl's phase when the stop was asked for
        self.steps_at_stop: int | None = None
        self.steps_at_sit: int | None = None
        self.contacts_at_sit: list | None = None
        self._held_since: float | None = None
        self.settle_s: float | None = None  # stop request → sit-down begins (crawl time)
        self._t_request: float | None = None

    def request_sit(self) -> None:
        """Safe from a signal handler: a flag the next step() acts on."""
        self._sit_requested = True

    @property
    def phase(self) -> str:
        if self._sitting:
            return self.sit.phase
        return "settle" if self._sit_requested else self.crawl.phase

    @property
    def stable(self) -> bool:
        return self.crawl.stable

    @property
    def sitting(self) -> bool:
        return self._sitting

    # a foot that has just touched down may not read contact yet while the body, moving on along
    # its COM path, is already held: wait for all four, but no longer than this
    CONTACT_WAIT_S = 0.5

    def _settled(self, state, t_s: float) -> bool:
        c = self.crawl
        if not c.walking or c.phase == "stop":
            return True
        if not (c.phase == "load" and c.stable):
            self._held_since = None
            return False
        if self._held_since is None:
            self._held_since = t_s
        return bool(np.all(state.foot_contact)) or t_s - self._held_since >= self.CONTACT_WAIT_S

    def step(self, state, t_s: float):
        if self._sitting:
            cmd = self.sit.step(state, t_s)
            self.done = self.sit.done
            return cmd
        if self._sit_requested:
            if self._t_request is None:
                self._t_request = t_s
                self.gate.closed = True
                self.stop_phase, self.steps_at_stop = self.crawl.phase, self.crawl.steps
                log.info("stop requested while %s: finishing the step, settling on four feet",
                         self.crawl.phase)
            if self._settled(state, t_s) and self._last_q is not None:
                self._begin_sit(state, t_s)
                return self.step(state, t_s)
        cmd = self.crawl.step(state, t_s)
        self._last_q = cmd.q
        return cmd

    def _begin_sit(self, state, t_s: float) -> None:
        from control.kinematics import forward
        feet = forward(self._last_q, self.crawl.geo)      # the last command: no jump in setpoint
        to = feet.copy()
        # down by the same amount for every foot, so far that the highest one is at the rest
        # pose's height (none folds beyond it) and the footprint stays where it stands
        to[:, 2] = feet[:, 2] + (self.sit.rest_feet[:, 2].max() - feet[:, 2].max())
        self.sit.sit_from(feet, to)
        self._sitting = True
        self.steps_at_sit = self.crawl.steps
        self.contacts_at_sit = [bool(c) for c in state.foot_contact]
        self.settle_s = t_s - self._t_request
        log.info("settled after %.2f s (%d steps since the stop request, feet in contact %s): "
                 "sitting down", self.settle_s, self.steps_at_sit - self.steps_at_stop,
                 self.contacts_at_sit)

    def report(self) -> dict:
        return {"steps": self.crawl.steps, "stop_phase": self.stop_phase,
                "steps_at_stop": self.steps_at_stop, "steps_at_sit": self.steps_at_sit,
                "contacts_at_sit": self.contacts_at_sit, "settle_s": self.settle_s,
                "crawl_stop_reason": self.crawl.stop_reason,
                "reached_goal_estimate": self.crawl.reached_goal,
                "estimated_x_m": float(self.crawl.pose_estimate()[0, 3]) if self.crawl.walking else 0.0}


class Walk:
    """Everything the walking service runs besides the loop: the crawl behind its gate, the
    perception worker, and the per-tick perception hook."""

    def __init__(self, cfg: Config, rig):
        from runtime import app
        from runtime.assembly import build_stack

        check_config(cfg, rig.world is not None)
        self.stack = build_stack(cfg, rig)
        self.crawl, self.gate, self.maps = self.stack.crawl, self.stack.gate, self.stack.maps
        self.onboard, self.jit = self.stack.onboard, self.stack.jit
        self.controller = WalkThenSit(self.crawl, self.gate, app.build_standup(cfg, hold_s=0.0))

    def on_tick(self, t_s: float) -> None:
        self.stack.on_tick(t_s, perceive=not self.controller.sitting)

    def show(self, sink) -> None:
        """Send the perception's records (frame, cloud, map_update, result) to `sink`: the live
        view, whose result records then carry the maps."""
        if self.onboard is not None:
            self.onboard.telemetry = sink

    def pose_fields(self) -> dict:
        """The estimate for a tick record, as a crossing logs it (docs/telemetry.md); copies."""
        crawl = self.crawl
        if not crawl.walking:
            return {}
        T = crawl.pose_estimate()
        return {"est_pos": T[:3, 3].copy(), "est_R": T[:3, :3].copy(), "feet": crawl.feet_estimate(),
                "stance": crawl.stance_mask().copy(), "foothold": crawl.swing_target}

    def report(self) -> dict:
        out = self.controller.report()
        self.jit.check()
        out["jit_compiled"] = list(self.jit.compiled)
        if self.onboard is not None:
            p = self.onboard
            out["perception"] = {"frames": p.frames, "rejected": p.rejected,
                                 "worker_failures": p.failures, "worker_restarts": p.worker.restarts,
                                 "worker_jit_compiled": list(p.jit_compiled)}
        return out

    def close(self) -> None:
        self.onboard = None
        self.stack.close()
