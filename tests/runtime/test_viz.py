"""Foxglove view: a real lockstep crossing served live (a WebSocket client on loopback receives
the transforms and grids) and logged, its log exported to MCAP and read back with the `mcap`
reader; the world ← odom ← body split of the estimate (REP-105); a service log's export."""
import json
import math

import numpy as np
import pytest

pytest.importorskip("foxglove")
from mcap.reader import make_reader  # noqa: E402

from runtime import config  # noqa: E402
from runtime.cli import main  # noqa: E402
from runtime.telemetry import TelemetryWriter, read_run  # noqa: E402
from runtime.viz.convert import TOPICS, Converter, quaternion, quat_to_matrix  # noqa: E402
from runtime.viz.export import export_mcap  # noqa: E402

from tests.runtime.foxglove_client import FoxgloveClient, free_port  # noqa: E402


def proto(schema, data):
    """A protobuf MCAP message (or its bytes) decoded with the schema the file carries."""
    data = getattr(data, "data", data)
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name)).FromString(data)


@pytest.fixture(scope="module")
def crossing(tmp_path_factory):
    """4 s of an onboard crossing in lockstep with the live view on and a client connected."""
    from runtime.commands.run import run_crossing
    tmp = tmp_path_factory.mktemp("viz")
    port = free_port()
    # the default camera (a rendered stereo pair, matched by the worker): its frames carry no
    # depth, /camera/points is the worker's own coarse cloud
    cfg = config.override(config.load(None), perception__mode="onboard", service__viz=True,
                          service__viz_port=port)
    client = FoxgloveClient("127.0.0.1", port).start()
    try:
        summary = run_crossing(cfg, duration_s=4.0, log_path=tmp / "telemetry.msgpack")
    finally:
        client.stop()
    return {"log": tmp / "telemetry.msgpack", "client": client, "summary": summary, "tmp": tmp}


def test_the_live_view_serves_transforms_and_grids_of_a_running_crossing(crossing):
    c = crossing["client"]
    assert c.server_info is not None and c.server_info["name"] == "rockstep"
    topics = {ch["topic"]: ch["schemaName"] for ch in c.channels.values()}
    assert topics["/tf"] == "foxglove.FrameTransforms"
    assert topics["/map/heights"] == "foxglove.Grid"
    # ticks are logged every 10th loop tick (50 Hz): nearly all of 4 s reach the client
    assert len(c.messages["/tf"]) > 150
    assert len(c.messages.get("/map/heights", [])) >= 1          # each worker result's map
    tf = c.decode("/tf")
    assert {t.child_frame_id for t in tf.transforms} >= {"odom", "body", "body_true"}
    grid = c.decode("/map/heights")
    assert grid.column_count == 481 and grid.cell_size.x == pytest.approx(0.005)
    h = np.frombuffer(grid.data, "<f4").reshape(-1, grid.column_count)
    assert h.shape == (201, 481) and 1000 < np.isfinite(h).sum() < h.size
    pc = c.decode("/camera/points")
    assert pc.frame_id == "world" and 1000 < len(pc.data) // pc.point_stride <= 5000


def read_mcap(path):
    """{topic: (schema name, count)} from the summary, and {topic: [(schema, message)]}."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        got = {ch.topic: (summary.schemas[ch.schema_id].name,
                          summary.statistics.channel_message_counts[cid])
               for cid, ch in summary.channels.items()}
        msgs = {}
        for schema, ch, m in reader.iter_messages():
            msgs.setdefault(ch.topic, []).append((schema, m))
    return got, msgs


@pytest.fixture(scope="module")
def exported(crossing, tmp_path_factory):
    out = tmp_path_factory.mktemp("mcap") / "run.mcap"
    assert main(["export", str(crossing["log"]), "--mcap", str(out)]) == 0
    recs = read_run(crossing["log"]).records
    kinds = {}
    for r in recs:
        kinds.setdefault(r["kind"], []).append(r)
    return {"kinds": kinds, **dict(zip(("got", "msgs"), read_mcap(out)))}


def test_export_writes_every_channel_with_its_schema_and_counts(exported):
    kinds, got, msgs = exported["kinds"], exported["got"], exported["msgs"]
    assert set(got) == set(TOPICS)
    for topic, (schema, _) in got.items():
        assert schema == TOPICS[topic].split(" ")[0], topic
    n_tick, n_frame = len(kinds["tick"]), len(kinds["frame"])
    results = kinds["result"]
    assert n_tick == 200 and n_frame >= 2 and len(results) >= 2
    # every channel's count, from the records it is made of; one cloud per worker result (every
    # frame of this stretch is accepted), a map per update (here over 0.5 s apart) and the final
    assert all(r["accepted"] for r in results) and len(kinds["cloud"]) == len(results)
    n_maps = len(kinds["map_update"]) + 1
    want = {"/loop": n_tick, "/safety": n_tick, "/joint_states": n_tick, "/tf": n_tick + n_frame,
            "/perception": len(results), "/camera/points": len(results),
            "/footholds": sum(r.get("feet") is not None for r in kinds["tick"]),
            "/map/heights": n_maps, "/map/cost": n_maps, "/truth/heights": 1}
    assert {t: n for t, (_, n) in got.items()} == want
    assert {t: len(m) for t, m in msgs.items()} == want
    for topic, pairs in msgs.items():
        schema = pairs[0][0]
        assert schema.encoding == ("jsonschema" if "JSON" in TOPICS[topic] else "protobuf"), topic
    # decoded values are the logged ones
    js = proto(*msgs["/joint_states"][0])
    assert [j.name for j in js.joints][:3] == ["FL_hip_roll", "FL_hip_pitch", "FL_knee"]
    assert [j.position for j in js.joints] == pytest.approx(list(kinds["tick"][0]["q"]))
    children = [{t.child_frame_id for t in proto(*m).transforms} for m in msgs["/tf"][-20:]]
    assert {"odom", "body", "camera", "body_true"} in children
    loop = json.loads(msgs["/loop"][5][1].data)
    assert loop["lateness_s"] == pytest.approx(kinds["tick"][5]["lateness_s"])


def grid_array(g):
    """A Grid's float32 field as an (nx, ny) map [ix, iy], and its (ix, iy) corner cell."""
    return np.frombuffer(g.data, "<f4").reshape(-1, g.column_count).T


def test_the_worker_cloud_is_exported_where_icp_placed_it(exported):
    """/camera/points: the worker's coarse cloud (float32, camera frame in the log) as a
    PointCloud in `world` at the pose it was fused at; its points lie on the true terrain."""
    kinds, msgs = exported["kinds"], exported["msgs"]
    truth = kinds["truth"][-1]
    H, c, o = truth["heights"], truth["cell_m"], np.asarray(truth["origin_xy"])
    for rec, (schema, m) in zip(kinds["cloud"], msgs["/camera/points"]):
        pc = proto(schema, m)
        assert pc.frame_id == "world" and pc.point_stride == 12
        pts = np.frombuffer(pc.data, "<f4").reshape(-1, 3)
        np.testing.assert_array_equal(pts, rec["points"])
        assert rec["points"].dtype == np.float32 and 1000 < len(pts) <= 5000
        T = rec["T_world_cam"]
        q = pc.pose.orientation
        assert (pc.pose.position.x, pc.pose.position.y, pc.pose.position.z) == pytest.approx(T[:3, 3])
        np.testing.assert_allclose(quat_to_matrix((q.x, q.y, q.z, q.w)), T[:3, :3], atol=1e-9)
        world = pts.astype(float) @ T[:3, :3].T + T[:3, 3]
        ij = np.round((world[:, :2] - o) / c).astype(int)
        z = H[ij[:, 0], ij[:, 1]]
        dz = np.abs(world[:, 2] - z)[np.isfinite(z)]
        # stereo points on rock faces stand off a cell's height; most lie on it within mm
        assert dz.size == len(pts) and np.median(dz) < 0.002, np.median(dz)


def test_maps_over_time_are_rebuilt_from_the_changed_cells(exported):
    """/map/heights and /map/cost: one Grid per map update (updates here are over 0.5 s apart),
    rebuilt from the cells each frame changed; the last equals the final map; then the final."""
    kinds, msgs = exported["kinds"], exported["msgs"]
    ups, final = kinds["map_update"], kinds["map"][-1]
    assert len(ups) >= 2 and np.all(np.diff([u["t_s"] for u in ups]) >= 0.5)
    for name in ("heights", "cost"):
        grids = [proto(*m) for m in msgs[f"/map/{name}"]]
        assert len(grids) == len(ups) + 1
        c = final["cell_m"]
        rebuilt = np.full(final[name].shape, np.nan, np.float32)
        g = grids[-2]
        a = grid_array(g)
        i0, j0 = np.round((np.array([g.pose.position.x, g.pose.position.y]) + c / 2
                           - final["origin_xy"]) / c).astype(int)
        rebuilt[i0:i0 + a.shape[0], j0:j0 + a.shape[1]] = a
        want = final[name]
        np.testing.assert_array_equal(np.isnan(rebuilt), np.isnan(want))
        ok = np.isfinite(want)
        np.testing.assert_allclose(rebuilt[ok], want[ok], rtol=1e-6, atol=1e-7)
        # the final map record, whole
        a = grid_array(grids[-1])
        assert a.shape == want.shape
        assert grids[-1].pose.position.x == pytest.approx(final["origin_xy"][0] - c / 2)
        # the log carries each window once, float32
        for u in ups:
            assert u[name].dtype == np.float32 and u[name].size < want.size / 4


def test_the_support_polygon_is_the_stance_feet_in_order(exported):
    """/footholds: a sphere per foot (stance green, swing orange), the stance feet's support
    polygon as a line loop round the body (FL, FR, HR, HL), the swinging leg's foothold."""
    kinds, msgs = exported["kinds"], exported["msgs"]
    ticks = [r for r in kinds["tick"] if r.get("feet") is not None]
    scenes = [proto(*m) for m in msgs["/footholds"]]
    assert len(scenes) == len(ticks) > 50
    three = 0
    for rec, sc in zip(ticks, scenes):
        (ent,) = sc.entities
        feet, stance = np.asarray(rec["feet"]), np.asarray(rec["stance"], bool)
        assert ent.frame_id == "world" and len(ent.spheres) == 4 + (rec.get("foothold") is not None)
        for f, s, sp in zip(feet, stance, ent.spheres):
            assert (sp.pose.position.x, sp.pose.position.y, sp.pose.position.z) == pytest.approx(f)
            assert (sp.color.g > 0.7) == bool(s)
        ring = [i for i in (0, 1, 3, 2) if stance[i]]
        (line,) = ent.lines
        assert line.type == 1                  # LINE_LOOP
        pts = np.array([(p.x, p.y, p.z) for p in line.points])
        np.testing.assert_allclose(pts, feet[ring], atol=1e-12)
        # round the body: the polygon's signed area has one sign whatever leg is lifted
        x, y = pts[:, 0], pts[:, 1]
        area = 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)
        assert area < -0.005, area             # clockwise seen from above, over 50 cm²
        three += len(ring) == 3
        if rec.get("foothold") is not None:
            sp = ent.spheres[-1].pose.position
            assert (sp.x, sp.y, sp.z) == pytest.approx(rec["foothold"])
    assert three > 10                          # the crawl swung legs in these 4 s


def test_odom_is_the_estimate_without_the_icp_corrections():
    """A correction of (3 cm, -2 cm, 0.05 rad) blended into the estimate over 0.2 s, as the
    estimator does: world ← odom takes it up and odom ← body goes on as dead reckoning."""
    conv = Converter({"kind": "header", "t_s": 1000.0})
    yaw, t_corr = 0.05, 1.0
    guess = np.eye(4)
    C = np.eye(4)
    C[:3, :3] = quat_to_matrix((0, 0, math.sin(yaw / 2), math.cos(yaw / 2)))
    C[:3, 3] = (0.03, -0.02, 0.0)
    conv.convert({"kind": "frame", "t_s": 0.5, "seq": 1, "pose_guess": guess})
    odom_xy = []
    for i in range(100):
        t = 0.02 * i
        dead = np.array([0.01 * t, 0.0, 0.15])             # dead reckoning: 1 cm/s along x
        if abs(t - t_corr) < 1e-9:
            conv.convert({"kind": "result", "t_s": t, "seq": 1, "accepted": True, "pose": C @ guess,
                          "stats": {}})
        frac = min(1.0, max(0.0, (t - t_corr) / 0.2)) if t >= t_corr else 0.0
        c = np.array([0.01 * (t_corr - 0.02), 0.0, 0.15])   # the estimate logged last
        Rz = quat_to_matrix((0, 0, math.sin(frac * yaw / 2), math.cos(frac * yaw / 2)))
        shift = C[:3, :3] @ c + C[:3, 3] - c
        est = Rz @ (dead - c) + c + frac * shift                   # what the estimator reports
        out = conv.convert({"kind": "tick", "t_s": t, "est_pos": est, "est_R": Rz})
        tf = {m.child_frame_id: m for topic, msg, _ in out if topic == "/tf"
              for m in proto(msg.get_schema(), msg.encode()).transforms}
        ob = tf["body"].translation
        odom_xy.append((ob.x, ob.y))
        np.testing.assert_allclose((ob.x, ob.y, ob.z), dead, atol=1e-9)
        q = tf["body"].rotation
        assert abs(q.z) < 1e-9 and q.w == pytest.approx(1.0)
    wo = tf["odom"]
    assert (wo.translation.x, wo.translation.y) == pytest.approx((0.03, -0.02), abs=1e-9)
    assert 2 * math.atan2(wo.rotation.z, wo.rotation.w) == pytest.approx(yaw)
    steps = np.diff(np.array(odom_xy), axis=0)
    assert np.abs(steps).max() < 0.0003        # continuous: no step beyond the 0.2 mm per tick


def test_quaternion_round_trips_every_branch():
    rng = np.random.default_rng(1)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        back = np.array(quaternion(quat_to_matrix(q)))
        assert min(np.abs(back - q).max(), np.abs(back + q).max()) < 1e-12


def test_a_service_log_exports_joint_states_and_safety(tmp_path):
    from runtime.logfiles import MsgpackTelemetry
    sink = MsgpackTelemetry(tmp_path, max_bytes=1 << 20, keep=2)
    for i in range(30):
        sink.put({"tick": 10 * i, "mode": "run", "phase": "hold", "q_cmd": np.zeros(12),
                  "kp": np.ones(12), "tau_ff": np.zeros(12), "t_s": 5000.0 + 0.02 * i,
                  "q": np.full(12, 0.01 * i), "qd": np.zeros(12), "tau": np.zeros(12), "faults": 0})
    sink.close()
    res = export_mcap(tmp_path / "telemetry.msgpack", tmp_path / "serve.mcap")
    assert res["messages"] == {"/joint_states": 30, "/safety": 30}
    with open(tmp_path / "serve.mcap", "rb") as f:
        msgs = [(s, m) for s, _, m in make_reader(f).iter_messages(topics=["/joint_states"])]
    last = proto(*msgs[-1])
    assert last.joints[11].position == pytest.approx(0.29)
    # log time: the header's wall clock plus the run time since the first record
    assert msgs[-1][1].log_time - msgs[0][1].log_time == int(round(29 * 0.02 * 1e9))


def test_export_of_a_bad_path_is_a_clear_error(tmp_path, capsys):
    assert main(["export", str(tmp_path / "none.msgpack"), "--mcap", str(tmp_path / "o.mcap")]) == 2
    assert "no such file" in capsys.readouterr().err
    with TelemetryWriter(tmp_path / "t.msgpack"):
        pass
    assert main(["export", str(tmp_path / "t.msgpack"), "--mcap", str(tmp_path)]) == 2
    assert "is a directory" in capsys.readouterr().err


def test_run_viz_without_a_crossing_is_a_config_error(capsys):
    assert main(["run", "--sim", "--perception", "off", "--viz"]) == 2
    assert "--viz" in capsys.readouterr().err


def test_the_service_sink_feeds_the_log_and_the_live_view(tmp_path):
    """[service] viz: serve's telemetry records go to the log and, off the control thread, to
    the live view (a free port)."""
    from runtime.logfiles import MsgpackTelemetry
    from runtime.viz.live import LiveSink, LiveView
    live = LiveView(port=0).start()
    assert live.port > 0
    sink = LiveSink(MsgpackTelemetry(tmp_path, max_bytes=1 << 20, keep=2), live)
    for i in range(20):
        assert sink.put({"tick": i, "mode": "run", "phase": "hold", "t_s": 1.0 + 0.02 * i,
                         "q": np.zeros(12), "faults": 0})
    sink.close()
    assert live.published == 40 and live.dropped == 0 and live.errors == 0
    assert len(read_run(tmp_path / "telemetry.msgpack").records) == 20


def test_map_updates_faster_than_2_hz_are_sent_merged_at_most_every_half_second():
    conv = Converter({"kind": "header", "t_s": 0.0})
    spec = {"shape": [40, 30], "cell_m": 0.005, "origin_xy": [0.1, -0.05]}
    sent = []

    def feed(rec):
        sent.extend((rec["t_s"], topic, msg) for topic, msg, _ in conv.convert(rec)
                    if topic.startswith("/map/"))
    for t, (i, j), v in ((1.0, (5, 5), 0.01), (1.2, (20, 10), 0.02), (1.3, (22, 12), 0.03)):
        feed({"kind": "map_update", "t_s": t, "seq": 1, "ij": [i, j], **spec,
              "heights": np.full((4, 3), v, np.float32), "cost": np.full((4, 3), 10 * v, np.float32)})
    feed({"kind": "tick", "t_s": 1.4})
    assert [t for t, topic, _ in sent if topic == "/map/heights"] == [1.0]
    feed({"kind": "tick", "t_s": 1.5})              # 0.5 s after the last send: the merged map
    assert [t for t, topic, _ in sent if topic == "/map/heights"] == [1.0, 1.5]
    assert conv.finish() == []
    g = proto(sent[-2][2].get_schema(), sent[-2][2].encode())
    a = grid_array(g)
    assert a.shape == (26 - 5, 15 - 5)            # the cells any update touched
    assert g.pose.position.x == pytest.approx(0.1 + 0.005 * 5 - 0.0025)
    assert a[0, 0] == pytest.approx(0.01) and a[22 - 5, 12 - 5] == pytest.approx(0.03)
    assert a[20 - 5, 10 - 5] == pytest.approx(0.02) and np.isnan(a[10, 0])
    # a last update held back is sent at the end of the log
    feed({"kind": "map_update", "t_s": 1.7, "seq": 2, "ij": [0, 0], **spec,
          "heights": np.zeros((2, 2), np.float32), "cost": np.zeros((2, 2), np.float32)})
    assert len(sent) == 4 and [topic for topic, _, _ in conv.finish()] == ["/map/heights", "/map/cost"]


def test_an_old_log_without_clouds_places_the_depth_image_at_the_result_pose():
    """Logs from before the cloud record: a frame's depth image back-projected, at the pose the
    result gives (the ICP-corrected one when accepted)."""
    conv = Converter({"kind": "header", "t_s": 0.0})
    K = np.array([[100.0, 0, 20], [0, 100.0, 15], [0, 0, 1]])
    depth = np.full((30, 40), 0.5, np.float32)
    T_bc = np.eye(4)
    T_bc[:3, 3] = (0.1, 0.0, 0.05)
    pose = np.eye(4)
    pose[:3, 3] = (0.3, 0.02, 0.15)
    conv.convert({"kind": "frame", "t_s": 1.0, "seq": 3, "depth": depth, "K": K, "T_body_cam": T_bc,
                  "pose_guess": np.eye(4)})
    out = conv.convert({"kind": "result", "t_s": 1.5, "seq": 3, "accepted": True, "pose": pose,
                        "stats": {}})
    (pc,) = [msg for topic, msg, _ in out if topic == "/camera/points"]
    pc = proto(pc.get_schema(), pc.encode())
    assert pc.frame_id == "world"
    assert (pc.pose.position.x, pc.pose.position.y, pc.pose.position.z) == pytest.approx((0.4, 0.02, 0.2))
    pts = np.frombuffer(pc.data, "<f4").reshape(-1, 3)
    assert len(pts) == (30 // 4 + 1) * (40 // 4) and np.all(pts[:, 2] == np.float32(0.5))
    assert any("no cloud records" in n for n in conv.notes)


def test_serve_with_viz_streams_transforms_footholds_and_maps(tmp_path):
    """`rockstep serve` walking on the simulated robot with [service] viz: a WebSocket client
    receives the transforms, the feet and support polygon, the worker's clouds and the map grids
    while it walks; the service log, exported, has the estimate's transforms."""
    import signal
    import time
    from pathlib import Path

    from tests.runtime.test_serve import WALK, NotifySocket, start
    port = free_port()
    state = tmp_path / "state"
    cfg = tmp_path / "walk.toml"
    cfg.write_text(WALK.format(state=state).replace(
        "[service]\n", f"[service]\nviz = true\nviz_port = {port}\n", 1))
    notify = NotifySocket(tmp_path / "notify")
    err = open(tmp_path / "stderr.txt", "w+")
    p = start(cfg, {"NOTIFY_SOCKET": notify.path}, err)
    client = None
    try:
        notify.collect(120.0, until=lambda m: "READY=1" in m.split("\n"))
        assert notify.times("READY=1"), Path(err.name).read_text()[-3000:]
        client = FoxgloveClient("127.0.0.1", port).start()
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and not (
                client.messages.get("/map/heights") and client.messages.get("/camera/points")
                and len(client.messages.get("/footholds", [])) > 20):
            time.sleep(0.2)
        p.send_signal(signal.SIGTERM)
        rc = p.wait(timeout=20)
    finally:
        if client is not None:
            client.stop()
        if p.poll() is None:
            p.kill()
        notify.close()
    assert rc == 0, Path(err.name).read_text()[-3000:]
    assert "live view: ws://127.0.0.1:%d" % port in Path(err.name).read_text()
    got = {t: len(m) for t, m in client.messages.items()}
    assert {"/tf", "/footholds", "/camera/points", "/map/heights", "/safety"} <= set(got), got
    tf = [client.decode("/tf", i) for i in range(len(client.messages["/tf"]))]
    frames = {t.child_frame_id: t for m in tf for t in m.transforms}
    assert {"odom", "body", "camera"} <= set(frames) and "body_true" not in frames
    assert frames["body"].translation.z > 0.05                   # standing, over the ground
    grid = client.decode("/map/heights")
    h = np.frombuffer(grid.data, "<f4").reshape(-1, grid.column_count)
    assert grid.frame_id == "world" and np.isfinite(h).sum() > 1000
    assert client.decode("/camera/points").frame_id == "world"
    scene = client.decode("/footholds")
    (ent,) = scene.entities
    assert len(ent.spheres) >= 4 and ent.lines[0].type == 1 and len(ent.lines[0].points) >= 3
    safety = client.decode("/safety")
    assert safety["mode"] in ("run", "hold")
    # the service log carries the estimate too: its export has the transforms
    res = export_mcap(state / "telemetry.msgpack", tmp_path / "serve.mcap")
    assert res["messages"]["/tf"] > 10 and res["messages"]["/footholds"] > 10
    assert res["messages"]["/tf"] <= res["messages"]["/joint_states"]
