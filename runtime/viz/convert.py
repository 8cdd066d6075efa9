"""Telemetry records (docs/telemetry.md) → Foxglove messages with the standard schemas; one
converter serves the MCAP export and the live view.

Frames (REP-105 names, the project's conventions): `world` is the controller's world (REP-105's
`map`: the start pose, x forward, z up); `odom` is the dead-reckoning frame, continuous; `body`
is the body (REP-103: x forward, y left, z up); `camera` is the left camera's optical frame
(OpenCV: x right, y down, z forward). The logs hold one estimate, dead reckoning with the ICP
corrections blended in (world ← body). world ← odom is rebuilt from the corrections the result
records carry (each blended in over the estimator's blend time, as the estimator does), and
odom ← body is the estimate with them taken out, so `odom` moves continuously and `world ← odom`
changes at each ICP correction. In simulation the true body pose is `body_true`, a child of
`world` (evaluation only; the controller never sees it).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np

from control.estimator import quat_to_matrix
from firmware_iface.messages import JOINT_NAMES, LEG_NAMES

BLEND_S = 0.2              # control.estimator.StateEstimator.correct's default blend time
TOPICS = {
    "/tf": "foxglove.FrameTransforms",
    "/map/heights": "foxglove.Grid",
    "/map/cost": "foxglove.Grid",
    "/truth/heights": "foxglove.Grid",
    "/camera/points": "foxglove.PointCloud",
    "/footholds": "foxglove.SceneUpdate",
    "/joint_states": "foxglove.JointStates",
    "/safety": "rockstep.Safety (JSON)",
    "/loop": "rockstep.LoopTiming (JSON)",
    "/perception": "rockstep.PerceptionResult (JSON)",
}
# JSON schemas of the plottable channels (Foxglove's Plot panel reads the fields by name)
JSON_SCHEMAS = {
    "/safety": ("rockstep.Safety", {"type": "object", "properties": {
        "mode": {"type": "string"}, "phase": {"type": "string"}, "faults": {"type": "integer"},
        "tick": {"type": "integer"}}}),
    "/loop": ("rockstep.LoopTiming", {"type": "object", "properties": {
        "lateness_s": {"type": "number"}, "compute_s": {"type": "number"}}}),
    "/perception": ("rockstep.PerceptionResult", {"type": "object", "properties": {
        "seq": {"type": "integer"}, "accepted": {"type": "boolean"},
        "latency_s": {"type": "number"}, "correction_m": {"type": "number"},
        "correction_deg": {"type": "number"}, "icp_rmse_m": {"type": "number"}}}),
}


def quaternion(R: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix (Shepperd's method: stable for every angle)."""
    m = np.asarray(R, float)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    return x, y, z, w




def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _homog(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


@dataclass
class _Correction:
    t0_s: float
    yaw: float
    shift: np.ndarray          # about the body position c at t0, as the estimator applies it
    c: np.ndarray

    def at(self, frac: float) -> np.ndarray:
        """The world-frame move after `frac` of the blend: p → Rz(f·yaw)(p − c) + c + f·shift."""
        Rz = _rot_z(frac * self.yaw)
        return _homog(Rz, self.c + frac * self.shift - Rz @ self.c)


@dataclass
class Converter:
    """Feed records in log order to `convert`; each returns [(topic, message, log_time_ns)].

    Messages are foxglove.messages objects, or dicts for the JSON channels. Log times are the
    header's wall-clock start plus the record's run time (t_s minus the first t_s)."""
    header: dict | None = None
    blend_s: float = BLEND_S
    cloud_stride: int = 4
    # map_update records rebuilt into whole maps, published at most every map_period_s (the live
    # view sets False: its result records carry the whole maps)
    window_maps: bool = True
    map_period_s: float = 0.5
    notes: set = field(default_factory=set)     # what the log lacked and what stood in for it

    def __post_init__(self):
        t0 = (self.header or {}).get("t_s")
        self._base_ns = int(float(t0) * 1e9) if isinstance(t0, (int, float)) and math.isfinite(t0) else 0
        self._t_first: float | None = None
        self._t_last = 0.0
        self._guess: dict = {}                  # frame seq → the pose guess sent with it
        self._folded = np.eye(4)                # world ← odom of the corrections fully blended in
        self._blending: list[_Correction] = []
        self._pos: np.ndarray | None = None
        self._body_cam: np.ndarray | None = None
        self._depth: dict = {}                  # frame seq → (depth, K, T_body_cam) of old logs
        self._clouds: set = set()               # seqs whose worker cloud was logged
        self._maps: dict | None = None          # the map rebuilt from map_update records
        self._map_due: float | None = None      # run time at which the rebuilt map is next sent
        self._map_sent_s = -math.inf
        import foxglove.messages as fm
        self._m = fm

    # -- time -----------------------------------------------------------------------------------
    def time_ns(self, t_s) -> int:
        if not (isinstance(t_s, (int, float)) and math.isfinite(t_s)):
            t_s = self._t_last                  # a record without a time: the latest seen
        if self._t_first is None:
            self._t_first = float(t_s)
        self._t_last = float(t_s)
        return self._base_ns + int(round((float(t_s) - self._t_first) * 1e9))

    def _stamp(self, ns: int):
        return self._m.Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)

    # -- frames ---------------------------------------------------------------------------------
    def world_odom(self, t_s: float) -> np.ndarray:
        """world ← odom at t_s: the ICP corrections applied up to then."""
        T = self._folded
        keep = []
        for c in self._blending:
            frac = min(1.0, max(0.0, (t_s - c.t0_s) / self.blend_s))
            if frac >= 1.0 and not keep:
                self._folded = T = c.at(1.0) @ T
                continue
            T = c.at(frac) @ T
            keep.append(c)
        self._blending = keep
        return T

    def _transform(self, ns: int, parent: str, child: str, T: np.ndarray):
        m = self._m
        x, y, z, w = quaternion(T[:3, :3])
        return m.FrameTransform(timestamp=self._stamp(ns), parent_frame_id=parent,
                                child_frame_id=child,
                                translation=m.Vector3(x=float(T[0, 3]), y=float(T[1, 3]),
                                                      z=float(T[2, 3])),
                                rotation=m.Quaternion(x=x, y=y, z=z, w=w))

    # -- records --------------------------------------------------------------------------------
    def convert(self, rec: dict) -> list:
        if not isinstance(rec, dict):
            return []
        fn = getattr(self, f"_on_{rec.get('kind')}", None)
        if fn is None:
            return []
        t_s = rec.get("t_s")
        ns = self.time_ns(t_s)
        out = []
        if self._map_due is not None and self._t_last >= self._map_due:
            out += self._map_grids(ns)
        return [(topic, msg, ns) for topic, msg in out + fn(rec, self._t_last, ns)]

    def finish(self) -> list:
        """What is still held back at the end of a log (the rebuilt map not yet sent)."""
        if self._map_due is None:
            return []
        ns = self.time_ns(self._t_last)
        return [(topic, msg, ns) for topic, msg in self._map_grids(ns)]

    def _on_tick(self, rec: dict, t_s: float, ns: int):
        m = self._m
        out = []
        if "lateness_s" in rec or "compute_s" in rec:
            out.append(("/loop", {k: float(rec[k]) for k in ("lateness_s", "compute_s")
                                  if isinstance(rec.get(k), (int, float))}))
        safety = {k: rec[k] for k in ("mode", "phase", "tick") if rec.get(k) is not None}
        if rec.get("faults") is not None:
            safety["faults"] = int(rec["faults"])
        if safety:
            out.append(("/safety", safety))
        q = rec.get("q")
        if q is not None:
            qd, tau = rec.get("qd"), rec.get("tau")
            joints = [m.JointState(name=name, position=float(q[i]),
                                   velocity=None if qd is None else float(qd[i]),
                                   effort=None if tau is None else float(tau[i]))
                      for i, name in enumerate(JOINT_NAMES[:len(q)])]
            out.append(("/joint_states", m.JointStates(timestamp=self._stamp(ns), joints=joints)))
        tfs = []
        pos = rec.get("est_pos")
        if pos is not None:
            pos = np.asarray(pos, float)
            self._pos = pos
            R = rec.get("est_R")
            if R is None:
                R = np.eye(3)
                self.notes.add("body orientation: the log holds no est_R, so body is published "
                               "level and facing +x")
            T_wb = _homog(np.asarray(R, float), pos)
            T_wo = self.world_odom(t_s)
            tfs += [self._transform(ns, "world", "odom", T_wo),
                    self._transform(ns, "odom", "body", np.linalg.inv(T_wo) @ T_wb)]
        if rec.get("true_pos") is not None:
            tp = np.asarray(rec["true_pos"], float)
            qt = rec.get("true_quat")
            tfs.append(self._transform(ns, "world", "body_true",
                                       _homog(np.eye(3) if qt is None else quat_to_matrix(qt), tp)))
        if self._body_cam is not None and pos is not None:
            tfs.append(self._transform(ns, "body", "camera", self._body_cam))
        if tfs:
            out.append(("/tf", m.FrameTransforms(transforms=tfs)))
        if rec.get("feet") is not None:
            out.append(("/footholds", self._feet_scene(rec, ns)))
        return out

    def _feet_scene(self, rec: dict, ns: int):
        """Feet (spheres: stance green, swing orange), the support polygon of the stance feet
        and, while a leg swings, its planned foothold (a blue sphere)."""
        m = self._m
        feet = np.asarray(rec["feet"], float)
        stance = np.asarray(rec.get("stance") if rec.get("stance") is not None
                            else np.ones(len(feet), bool), bool)
        ident = m.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)

        def sphere(p, rgba, d=0.02):
            return m.SpherePrimitive(pose=m.Pose(position=m.Vector3(x=float(p[0]), y=float(p[1]),
                                                                     z=float(p[2])),
                                                 orientation=ident),
                                     size=m.Vector3(x=d, y=d, z=d),
                                     color=m.Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3]))
        spheres = [sphere(f, (0.1, 0.8, 0.2, 1.0) if s else (1.0, 0.6, 0.1, 1.0))
                   for f, s in zip(feet, stance)]
        lines = []
        # the polygon in leg order FL, FR, HR, HL goes round the body, not across it
        ring = [i for i in (0, 1, 3, 2) if i < len(feet) and stance[i]]
        if len(ring) >= 2:
            pts = [m.Point3(x=float(feet[i, 0]), y=float(feet[i, 1]), z=float(feet[i, 2])) for i in ring]
            lines.append(m.LinePrimitive(type=m.LinePrimitiveLineType.LineLoop,
                                         pose=m.Pose(position=m.Vector3(x=0.0, y=0.0, z=0.0),
                                                     orientation=ident),
                                         thickness=0.004, scale_invariant=False, points=pts,
                                         color=m.Color(r=0.2, g=0.4, b=1.0, a=1.0)))
        target = rec.get("foothold")
        if target is not None:
            spheres.append(sphere(target, (0.2, 0.4, 1.0, 0.8), 0.025))
        meta = [m.KeyValuePair(key="stance", value="".join(
            LEG_NAMES[i] + " " for i in range(len(feet)) if stance[i]).strip())]
        ent = m.SceneEntity(timestamp=self._stamp(ns), frame_id="world", id="feet",
                            frame_locked=False, metadata=meta, spheres=spheres, lines=lines)
        return m.SceneUpdate(entities=[ent])

    def _on_frame(self, rec: dict, t_s: float, ns: int):
        if rec.get("pose_guess") is not None:
            self._guess[rec.get("seq")] = np.asarray(rec["pose_guess"], float)
        if rec.get("T_body_cam") is not None:
            self._body_cam = np.asarray(rec["T_body_cam"], float)
        out = []
        if self._body_cam is not None:
            out.append(("/tf", self._m.FrameTransforms(
                transforms=[self._transform(ns, "body", "camera", self._body_cam)])))
        depth, K = rec.get("depth"), rec.get("K")
        if depth is not None and K is not None and self._body_cam is not None:
            # a log without the worker's clouds (older ones): the result's pose places this
            # depth image's points instead; only the newest frames are kept for that
            self._depth[rec.get("seq")] = (depth, np.asarray(K, float), self._body_cam)
            for seq in list(self._depth)[:-2]:
                del self._depth[seq]
        return out

    def _on_cloud(self, rec: dict, t_s: float, ns: int):
        """The worker's coarse cloud (camera frame) at the world ← camera pose it was fused at:
        a PointCloud in `world` (placed as ICP aligned it, where the map is built from it)."""
        pts = np.asarray(rec["points"], "<f4").reshape(-1, 3)
        self._clouds.add(rec.get("seq"))
        self._depth.pop(rec.get("seq"), None)
        t_cap = rec.get("t_capture_s")
        stamp_ns = self.time_ns_of(t_cap) if isinstance(t_cap, (int, float)) else ns
        return [("/camera/points", self.cloud(pts, np.asarray(rec["T_world_cam"], float), stamp_ns))]

    def time_ns_of(self, t_s: float) -> int:
        """The log time of a run time (without moving the converter's clock)."""
        t0 = self._t_first if self._t_first is not None else float(t_s)
        return self._base_ns + int(round((float(t_s) - t0) * 1e9))

    def cloud(self, pts: np.ndarray, T_world_cam: np.ndarray, ns: int):
        """(N, 3) camera-frame points as a PointCloud in `world`, its pose T_world_cam."""
        m = self._m
        x, y, z, w = quaternion(T_world_cam[:3, :3])
        t = T_world_cam[:3, 3]
        f32 = m.PackedElementFieldNumericType.Float32
        return m.PointCloud(timestamp=self._stamp(ns), frame_id="world",
                            pose=m.Pose(position=m.Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])),
                                        orientation=m.Quaternion(x=x, y=y, z=z, w=w)),
                            point_stride=12,
                            fields=[m.PackedElementField(name=n, offset=4 * i, type=f32)
                                    for i, n in enumerate("xyz")],
                            data=np.ascontiguousarray(pts, "<f4").tobytes())

    def _depth_cloud(self, seq, T_world_body: np.ndarray, ns: int):
        depth, K, T_body_cam = self._depth.pop(seq)
        s = self.cloud_stride
        v, u = np.mgrid[0:depth.shape[0]:s, 0:depth.shape[1]:s]
        z = np.asarray(depth)[::s, ::s].astype(np.float64)
        ok = np.isfinite(z) & (z > 0)
        z, u, v = z[ok], u[ok], v[ok]
        pts = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)
        self.notes.add(f"/camera/points: the log holds no cloud records; the frames' depth images "
                       f"back-projected (every {self.cloud_stride}th pixel) stand in")
        return self.cloud(pts, T_world_body @ T_body_cam, ns)

    def _on_result(self, rec: dict, t_s: float, ns: int):
        stats = rec.get("stats") or {}
        guess = self._guess.pop(rec.get("seq"), None)
        pose = rec.get("pose")
        if rec.get("accepted") and guess is not None and pose is not None:
            C = np.asarray(pose, float) @ np.linalg.inv(guess)
            yaw = math.atan2(C[1, 0], C[0, 0])
            c = self._pos if self._pos is not None else np.zeros(3)
            shift = _rot_z(yaw) @ c + C[:3, 3] - c
            if np.any(np.abs(shift) > 1e-12) or abs(yaw) > 1e-12:
                self.world_odom(t_s)
                self._blending.append(_Correction(t_s, yaw, shift, c.copy()))
        msg = {"seq": int(rec.get("seq", -1)), "accepted": bool(rec.get("accepted"))}
        if isinstance(rec.get("t_capture_s"), (int, float)):
            msg["latency_s"] = float(t_s - rec["t_capture_s"])
        for k, v in stats.items():
            if isinstance(v, bool) or isinstance(v, (int, float)):
                msg[k] = v if isinstance(v, bool) or math.isfinite(v) else None
            elif isinstance(v, str):
                msg[k] = v
        out = [("/perception", msg)]
        seq = rec.get("seq")
        if seq in self._depth and seq not in self._clouds and pose is not None:
            T = pose if rec.get("accepted") or guess is None else guess
            out.append(("/camera/points", self._depth_cloud(seq, np.asarray(T, float), ns)))
        maps = rec.get("maps")
        if maps and rec.get("cell_m") and rec.get("origin_xy") is not None:
            out += self._grids(maps, rec["cell_m"], rec["origin_xy"], ns, "/map")
        return out

    def _on_map(self, rec: dict, t_s: float, ns: int):
        self._map_due = None                    # the final map supersedes the rebuilt one
        return self._grids(rec, rec["cell_m"], rec["origin_xy"], ns, "/map")

    def _on_map_update(self, rec: dict, t_s: float, ns: int):
        """The cells a frame changed, written into the rebuilt maps; sent at once if the last
        send is map_period_s old, else at the first record past that."""
        if not self.window_maps:
            return []
        shape = tuple(int(n) for n in rec["shape"])
        mp = self._maps
        if mp is None or mp["shape"] != shape:
            mp = self._maps = {"shape": shape, "cell_m": float(rec["cell_m"]),
                               "origin_xy": [float(v) for v in rec["origin_xy"]],
                               "heights": np.full(shape, np.nan, np.float32),
                               "cost": np.full(shape, np.nan, np.float32), "box": None}
        i0, j0 = (int(v) for v in rec["ij"])
        h = np.asarray(rec["heights"])
        i1, j1 = i0 + h.shape[0], j0 + h.shape[1]
        mp["heights"][i0:i1, j0:j1] = h
        mp["cost"][i0:i1, j0:j1] = np.asarray(rec["cost"])
        b = mp["box"]
        mp["box"] = (i0, i1, j0, j1) if b is None else (min(b[0], i0), max(b[1], i1),
                                                        min(b[2], j0), max(b[3], j1))
        self._map_due = max(t_s, self._map_sent_s + self.map_period_s)
        return self._map_grids(ns) if t_s >= self._map_due else []

    def _map_grids(self, ns: int) -> list:
        """The rebuilt maps over the cells any update touched (a Grid placed where they are)."""
        mp = self._maps
        self._map_due = None
        self._map_sent_s = self._t_last
        i0, i1, j0, j1 = mp["box"]
        c = mp["cell_m"]
        origin = (mp["origin_xy"][0] + c * i0, mp["origin_xy"][1] + c * j0)
        return [(f"/map/{name}", self.grid(mp[name][i0:i1, j0:j1], c, origin, ns,
                                           "height_m" if name == "heights" else name))
                for name in ("heights", "cost")]

    def _on_truth(self, rec: dict, t_s: float, ns: int):
        return self._grids(rec, rec["cell_m"], rec["origin_xy"], ns, "/truth", ("heights",))

    def _grids(self, maps: dict, cell_m: float, origin_xy, ns: int, prefix: str,
               names=("heights", "cost")):
        out = []
        for name in names:
            a = maps.get(name)
            if a is not None:
                out.append((f"{prefix}/{name}", self.grid(np.asarray(a), float(cell_m), origin_xy,
                                                          ns, "height_m" if name == "heights" else name)))
        return out

    def grid(self, a: np.ndarray, cell_m: float, origin_xy, ns: int, field_name: str):
        """A (nx, ny) map indexed [ix, iy], cell centres at origin + cell·index, as a Grid in
        `world` (rows along y, columns along x; NaN cells stay NaN: unknown)."""
        m = self._m
        nx = a.shape[0]
        corner = (float(origin_xy[0]) - cell_m / 2, float(origin_xy[1]) - cell_m / 2)
        return m.Grid(timestamp=self._stamp(ns), frame_id="world",
                      pose=m.Pose(position=m.Vector3(x=corner[0], y=corner[1], z=0.0),
                                  orientation=m.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
                      column_count=nx, cell_size=m.Vector2(x=cell_m, y=cell_m),
                      row_stride=4 * nx, cell_stride=4,
                      fields=[m.PackedElementField(
                          name=field_name, offset=0, type=m.PackedElementFieldNumericType.Float32)],
                      data=np.ascontiguousarray(a.T, dtype="<f4").tobytes())


class Publisher:
    """Channels on one foxglove Context, made on first use of a topic."""

    def __init__(self, context):
        self.context = context
        self.channels: dict = {}
        self.counts: dict = {}

    def log(self, topic: str, msg, log_time_ns: int) -> None:
        ch = self.channels.get(topic)
        if ch is None:
            ch = self.channels[topic] = self._channel(topic, msg)
        ch.log(msg, log_time=log_time_ns)
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def declare(self, topics=TOPICS) -> None:
        """Make the channels now, so a live client can subscribe before the first message."""
        for topic, schema in topics.items():
            if topic not in self.channels:
                self.channels[topic] = self._channel(topic, {} if topic in JSON_SCHEMAS else
                                                     schema.split(".")[-1])

    def _channel(self, topic: str, msg):
        """A JSON channel for a dict, else the SDK's channel of the message's schema (`msg` a
        message or the schema's name)."""
        import foxglove
        import foxglove.channels as fc
        if isinstance(msg, dict):
            name, schema = JSON_SCHEMAS.get(topic, ("rockstep.Record", {"type": "object"}))
            return foxglove.Channel(topic, schema=foxglove.Schema(
                name=name, encoding="jsonschema", data=json.dumps(schema).encode()),
                message_encoding="json", context=self.context)
        name = msg if isinstance(msg, str) else type(msg).__name__
        return getattr(fc, name + "Channel")(topic, context=self.context)

    def close(self) -> None:
        for ch in self.channels.values():
            ch.close()
