"""CAN options: any python-can interface, bit rate, receive filters and python-can's own
configuration file, on the `virtual` interface against the emulated nodes; an interface whose
hardware is absent is one clear DriverError (exit 3 from serve)."""
import subprocess
import sys
from pathlib import Path

import pytest

can = pytest.importorskip("can")

from firmware_iface import can_protocol as cp  # noqa: E402
from firmware_iface.can_driver import CanDriver, bus_options  # noqa: E402
from firmware_iface.errors import DriverOpenError  # noqa: E402
from runtime.cli import main  # noqa: E402
from tests.firmware_iface.test_can_driver import Nodes, hold  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


def test_bus_options_are_built_from_the_configuration():
    ids = cp.CanIds()
    assert bus_options("socketcan", "can0", ids) == {"receive_own_messages": False,
                                                    "interface": "socketcan", "channel": "can0"}
    kw = bus_options("pcan", "PCAN_USBBUS1", ids, bitrate=1_000_000, receive_filters="auto")
    assert kw["interface"] == "pcan" and kw["bitrate"] == 1_000_000
    wanted = {f["can_id"] for f in kw["can_filters"]}
    assert wanted == {ids.host_id, *ids.foot_ids, ids.imu_id, ids.imu_id + 1, ids.imu_id + 2}
    assert all(f["can_mask"] == 0x7FF and not f["extended"] for f in kw["can_filters"])
    # nothing given: python-can's configuration decides, from the named section
    assert bus_options(None, None, ids, config_context="robot") == {
        "receive_own_messages": False, "config_context": "robot"}
    with pytest.raises(ValueError, match="receive_filters"):
        bus_options("virtual", "x", ids, receive_filters="some")


def test_auto_filters_keep_foreign_ids_out_of_the_driver():
    nodes = Nodes()
    noise = can.Bus(interface="virtual", channel=nodes.channel)
    try:
        for filters, unexpected in (("off", 3), ("auto", 0)):
            with CanDriver("virtual", nodes.channel, clock=nodes.clock, read_timeout_s=0.01,
                           receive_filters=filters) as d:
                nodes.tick()
                s = d.read()
                for aid in (0x100, 0x555, 0x7F0):
                    noise.send(can.Message(arbitration_id=aid, data=b"\x00", is_extended_id=False))
                d.write(hold(s))
                nodes.tick()
                s = d.read()
                assert d.bus_stats.unexpected == unexpected, filters
                assert d.bus_stats.replies >= 24 and s.q.shape == (12,)     # readings go on
    finally:
        noise.shutdown()
        nodes.close()


def test_python_can_configuration_file_is_honoured(tmp_path, monkeypatch):
    """can_interface and can_channel empty: the section [robot] of ~/.canrc names them."""
    nodes = Nodes()
    try:
        monkeypatch.setenv("HOME", str(tmp_path))
        for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
            monkeypatch.delenv(var, raising=False)
        (tmp_path / ".canrc").write_text(f"[robot]\ninterface = virtual\nchannel = {nodes.channel}\n"
                                         "bitrate = 500000\n")
        with CanDriver("", "", clock=nodes.clock, read_timeout_s=0.01, config_context="robot") as d:
            nodes.tick()
            s = d.read()
            d.arm()
            nodes.tick()
            s = d.read()
            d.write(hold(s))
            nodes.tick()
            assert not d.read().faults and nodes.emu.core.commands == 1
        cfg = tmp_path / "c.toml"
        cfg.write_text("[driver]\nkind = 'can'\ncan_interface = ''\ncan_channel = ''\n"
                       "can_config_context = 'robot'\n")
        assert main(["config", "check", str(cfg)]) == 0
        cfg.write_text(cfg.read_text().replace("'robot'", "'other'"))
        assert main(["config", "check", str(cfg)]) == 2
    finally:
        nodes.close()


def test_config_check_takes_any_python_can_interface(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[driver]\nkind = 'can'\ncan_interface = 'pcan'\ncan_channel = 'PCAN_USBBUS1'\n"
                   "can_bitrate = 1000000\ncan_filters = 'auto'\n")
    assert main(["config", "check", str(cfg)]) == 0, capsys.readouterr().err
    cfg.write_text("[driver]\nkind = 'can'\ncan_interface = 'pcan-usb'\n")
    assert main(["config", "check", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "'pcan-usb' is not a python-can interface" in err and "kvaser" in err


def test_an_absent_adapter_is_a_driver_error_and_serve_exits_3(tmp_path):
    with pytest.raises(DriverOpenError, match="cannot open CAN pcan:PCAN_USBBUS1"):
        CanDriver("pcan", "PCAN_USBBUS1", bitrate=1_000_000).open()
    cfg = tmp_path / "c.toml"
    cfg.write_text("[driver]\nkind = 'can'\ncan_interface = 'pcan'\ncan_channel = 'PCAN_USBBUS1'\n"
                   f"[service]\nmlock = false\nrt_priority = 0\ntelemetry_dir = '{tmp_path}'\n")
    r = subprocess.run([sys.executable, "-m", "runtime.cli", "serve", "--config", str(cfg)],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 3, r.stderr[-2000:]
    assert "driver: cannot open CAN pcan:PCAN_USBBUS1" in r.stderr and "Traceback" not in r.stderr
