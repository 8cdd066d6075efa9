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
    # the ideal camera: /camera/points is the logged depth image back-projected, and a rendered
    # pair's frames carry no depth (the worker's own cloud is not logged yet)
    cfg = config.override(config.load(None), perception__mode="onboard", service__viz=True,
                          service__viz_port=port, camera__stereo="ideal")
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


def test_export_writes_every_channel_with_its_schema_and_counts(crossing, tmp_path):
    out = tmp_path / "run.mcap"
    assert main(["export", str(crossing["log"]), "--mcap", str(out)]) == 0
    recs = read_run(crossing["log"]).records
    kinds = {k: [r for r in recs if r["kind"] == k] for k in ("tick", "frame", "result")}
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        got = {ch.topic: (summary.schemas[ch.schema_id].name,
                          summary.statistics.channel_message_counts[cid])
               for cid, ch in summary.channels.items()}
        msgs = {}
        for schema, ch, m in reader.iter_messages():
            msgs.setdefault(ch.topic, []).append((schema, m))
    assert set(got) == set(TOPICS)
    for topic, (schema, _) in got.items():
        assert schema == TOPICS[topic].split(" ")[0], topic
    n_tick, n_frame = len(kinds["tick"]), len(kinds["frame"])
    assert n_tick == 200 and n_frame >= 2 and len(kinds["result"]) >= 1
    assert got["/loop"][1] == got["/safety"][1] == got["/joint_states"][1] == n_tick
    assert got["/tf"][1] == n_tick + n_frame
    assert got["/camera/points"][1] == n_frame
    assert got["/perception"][1] == len(kinds["result"])
    assert got["/map/heights"][1] == got["/map/cost"][1] == got["/truth/heights"][1] == 1
    # decoded values are the logged ones
    js = proto(*msgs["/joint_states"][0])
    assert [j.name for j in js.joints][:3] == ["FL_hip_roll", "FL_hip_pitch", "FL_knee"]
    assert [j.position for j in js.joints] == pytest.approx(list(kinds["tick"][0]["q"]))
    final = next(r for r in recs if r["kind"] == "map")
    g = proto(*msgs["/map/heights"][0])
    h = np.frombuffer(g.data, "<f4").reshape(-1, g.column_count).T
    np.testing.assert_array_equal(np.isnan(h), np.isnan(final["heights"]))
    np.testing.assert_allclose(h[np.isfinite(h)], final["heights"][np.isfinite(final["heights"])],
                               atol=1e-6)
    assert g.pose.position.x == pytest.approx(final["origin_xy"][0] - 0.0025)
    children = [{t.child_frame_id for t in proto(*m).transforms} for m in msgs["/tf"][-20:]]
    assert {"odom", "body", "camera", "body_true"} in children
    loop = json.loads(msgs["/loop"][5][1].data)
    assert loop["lateness_s"] == pytest.approx(kinds["tick"][5]["lateness_s"])
    pc = proto(*msgs["/camera/points"][0])
    assert pc.frame_id == "camera" and len(pc.data) // pc.point_stride > 1000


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
