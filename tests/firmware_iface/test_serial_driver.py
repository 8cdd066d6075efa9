"""SerialDriver against the emulated firmware over a real pty (pyserial, os.openpty)."""
import os
import sys
import threading
import time

import numpy as np
import pytest

from firmware_iface import protocol as P
from firmware_iface.errors import DriverDisconnected, DriverError, DriverOpenError
from firmware_iface.messages import Fault, JointCommand, JointLimits
from firmware_iface.serial_driver import SerialDriver
from runtime import app, config
from runtime.clock import WallClock
from runtime.loop import ControlLoop
from runtime.safety import Mode
from sim_backend.firmware_emu import FaultInjection


class Hub:
    """The emulator running in real time in a thread (tests drive the host side)."""

    def __init__(self, tmp_path, faults=None, **driver_keys):
        cfg = config.override(config.load(None), **{f"driver__{k}": v for k, v in driver_keys.items()})
        self.link_path = str(tmp_path / "hub")
        self.emu = app.build_emulator(cfg, pty_link=self.link_path, faults=faults)
        self.thread = threading.Thread(target=self.emu.run, daemon=True)
        self.thread.start()

    @property
    def core(self):
        return self.emu.core

    def close(self):
        self.emu.stop()
        self.thread.join(5)
        self.emu.close()


@pytest.fixture
def hub(tmp_path):
    old = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)     # two real-time loops in one process: hand the GIL over often
    h = Hub(tmp_path)
    yield h
    h.close()
    sys.setswitchinterval(old)


LIMITS = JointLimits.littledog()


def hold(state):
    """Stay where you are (a resting leg can sag a little past its nominal range)."""
    return JointCommand(q=np.clip(state.q, LIMITS.q_min, LIMITS.q_max), kp=np.full(12, 2.0),
                        kd=np.full(12, 0.1))

class _Hold:
    """A controller that holds the reading it is given."""
    done = False

    def step(self, state, t_s):
        return hold(state)


def hold_loop(d):
    """A 200 Hz wall-clock loop holding the robot through driver d, with its supervisor."""
    from runtime.safety import Supervisor
    sup = Supervisor(d.limits, max_tilt_rad=1.5, hold_ticks=10)
    return sup, ControlLoop(WallClock(0.0002), d, _Hold(), sup, rate_hz=200.0, stats_capacity=4096)



def wait_for(cond, timeout_s=2.0):
    t_end = time.perf_counter() + timeout_s
    while time.perf_counter() < t_end:
        if cond():
            return True
        time.sleep(0.005)
    return False


def test_hello_read_arm_command_ping(hub):
    with SerialDriver(hub.link_path, read_timeout_s=0.1) as d:
        assert d.hub.role == "hub" and d.hub.watchdog_ms == 100
        s = d.read()
        assert s.faults & Fault.DISARMED and s.q.shape == (12,)
        d.write(hold(s))                       # disarmed: the driver does not send it
        assert d.link.commands_suppressed == 1 and hub.core.commands == 0
        d.arm()
        s = d.read()
        assert not s.faults & (Fault.DISARMED | Fault.WATCHDOG)
        for _ in range(20):
            d.write(hold(s))
            s = d.read()
        assert wait_for(lambda: hub.core.commands == 20)
        assert hub.core.armed.all() and np.allclose(hub.core.kp, 2.0)
        rtts = [d.ping(i) for i in range(20)]
        assert all(r is not None for r in rtts)
        assert d.decoder.stats.rejected == 0 and d.health.read_timeouts == 0


def test_missing_port_and_silent_port_are_open_errors(tmp_path):
    with pytest.raises(DriverOpenError, match="cannot open"):
        SerialDriver(str(tmp_path / "nothing")).open()
    master, slave = os.openpty()          # a port with nobody behind it
    try:
        d = SerialDriver(os.ttyname(slave), hello_timeout_s=0.05)
        with pytest.raises(DriverOpenError, match="no Hello"):
            d.open()
    finally:
        os.close(master)
        os.close(slave)


def test_protocol_version_mismatch_is_refused():
    import tty
    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        def fake_hub():
            time.sleep(0.02)
            os.write(master, P.encode(P.Hello(version=9, role="hub"), 0))
        threading.Thread(target=fake_hub, daemon=True).start()
        with pytest.raises(DriverOpenError, match="protocol 9"):
            SerialDriver(os.ttyname(slave), hello_timeout_s=0.5).open()
    finally:
        os.close(master)
        os.close(slave)


@pytest.mark.parametrize("faults, counter", [
    (FaultInjection(corrupt_p=0.2, seed=1), "rejected"),
    (FaultInjection(duplicate_p=0.3, seed=2), "stale_states"),
    (FaultInjection(drop_p=0.2, seed=3), "dropped"),
    (FaultInjection(delay_s=0.003), "delayed"),
])
def test_reads_survive_injected_link_faults(tmp_path, faults, counter):
    h = Hub(tmp_path, faults=faults)
    try:
        with SerialDriver(h.link_path, read_timeout_s=0.1, hello_timeout_s=2.0) as d:
            for _ in range(20):                 # the Arm answer itself may be lost: retry
                try:
                    d.arm(timeout_s=0.5)   # generous: the emulator may be starved on a loaded machine
                    break
                except DriverError:
                    pass
            assert d.armed
            n_ok = 0
            t_prev = -1.0
            comms = 0
            for _ in range(150):
                try:
                    s = d.read()
                except DriverError:
                    continue
                d.write(hold(s))
                assert s.t_s >= t_prev            # never an older state (two answers may share a cycle)
                t_prev = s.t_s
                n_ok += 1
                comms += bool(s.faults & Fault.COMMS)
            assert n_ok > 100
            st = d.decoder.stats
            assert st.frames == st.ok + st.rejected
            if counter == "rejected":
                assert st.rejected > 10 and comms > 0
            elif counter == "stale_states":
                assert d.link.stale_states > 10 and h.emu.serial.stale_commands == 0
            elif counter == "dropped":
                assert h.emu.serial.rx_dropped > 5 and st.lost > 5
            else:
                assert st.rejected == 0
    finally:
        h.close()


def test_unplug_raises_typed_error_loop_goes_safe_and_reconnects_disarmed(hub):
    """The pty closes mid-run: DriverDisconnected, the supervisor goes limp, the hub's watchdog
    trips; when the port returns the driver reconnects but nothing moves until arm()."""
    d = SerialDriver(hub.link_path, read_timeout_s=0.05, reconnect_s=0.05).open()
    d.arm()

    sup, loop = hold_loop(d)
    errors = []
    orig_read = d._read

    def spy_read(timeout_s):
        try:
            return orig_read(timeout_s)
        except DriverError as e:
            errors.append(type(e))
            raise

    d._read = spy_read

    hub.emu.unplug(after_s=0.4, for_s=0.5)
    loop.run(1.6)
    try:
        assert DriverDisconnected in errors
        assert all(issubclass(e, DriverError) for e in errors)
        assert sup.mode == Mode.LIMP and loop.driver_errors > 0
        assert d.link.disconnects == 1 and d.link.reconnects == 1 and d.connected
        assert not d.armed
        assert len(hub.core.trips) == 1 and hub.core.faults & Fault.WATCHDOG
        # Reconnected and reading, but disarmed: commands are not sent and the hub stays latched.
        n_cmd = hub.core.commands
        for _ in range(20):
            s = d.read()
            d.write(hold(s))
        assert s.faults & Fault.DISARMED and s.faults & Fault.WATCHDOG
        assert hub.core.commands == n_cmd and not hub.core.armed.any()
        d.arm()
        s = d.read()
        d.write(hold(s))
        assert wait_for(lambda: hub.core.commands == n_cmd + 1)
        assert hub.core.armed.all() and not hub.core.faults
    finally:
        d.close()


class PtyPeer:
    """The far end of a raw pty pair: answers Hello, streams states, and can close its end."""

    def __init__(self):
        import tty

        self.master, slave = os.openpty()
        tty.setraw(slave)
        self.path = os.ttyname(slave)
        os.close(slave)                      # the driver opens its own end by path
        self.stop = threading.Event()
        self.raw: list[bytes] = []           # bytes to send between two state frames
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self):
        import select

        from firmware_iface.messages import RobotState

        dec, seq, next_state = P.FrameDecoder(), 0, 0.0
        while not self.stop.is_set():
            r, _, _ = select.select([self.master], [], [], 0.002)
            try:
                msgs = dec.feed(os.read(self.master, 4096)) if r else []
                for _, m in msgs:
                    if isinstance(m, P.Hello):
                        os.write(self.master, P.encode(P.Hello(role="hub", watchdog_ms=100), seq))
                        seq += 1
                while self.raw:
                    os.write(self.master, self.raw.pop(0))
                if time.perf_counter() >= next_state:
                    os.write(self.master, P.encode(RobotState(t_s=seq * 1e-3), seq))
                    seq += 1
                    next_state = time.perf_counter() + 0.002
            except OSError:          # nobody on the other end yet
                pass

    def close(self):
        self.stop.set()
        self.thread.join(2)
        os.close(self.master)


def test_one_unplug_is_one_disconnect_however_many_calls_it_refuses():
    peer = PtyPeer()
    d = SerialDriver(peer.path, read_timeout_s=0.02, reconnect_s=0.02, hello_timeout_s=1.0).open()
    try:
        for _ in range(5):
            d.read()
        peer.close()                           # the hub's end goes away, and stays away
        refused = 0
        t_end = time.perf_counter() + 0.3
        while time.perf_counter() < t_end:     # a 500 Hz loop keeps reading and writing
            for call in (d.read, lambda: d.write(JointCommand())):
                try:
                    call()
                except DriverDisconnected:
                    refused += 1
            time.sleep(0.002)
        assert refused > 100 and d.link.reconnect_attempts >= 5
        assert d.health.disconnects == 1 and d.link.disconnects == 1
    finally:
        d.close()


def test_a_flood_of_one_byte_frames_costs_each_read_one_budget_and_loses_nothing():
    from firmware_iface.errors import DriverTimeout

    peer = PtyPeer()
    d = SerialDriver(peer.path, read_timeout_s=0.02, hello_timeout_s=1.0).open()
    try:
        for _ in range(3):
            d.read()
        st = d.decoder.stats
        states0 = d.link.states
        peer.raw.append(b"\x01\x00" * 16384)             # 32 kB of one-byte frames, then states
        frames, fed, t_end = [], [], time.perf_counter() + 3.0
        while (st.short < 16384 or d.link.states < states0 + 5) and time.perf_counter() < t_end:
            f0, b0 = st.frames, st.bytes_in
            try:
                d.read()
            except DriverTimeout:
                pass
            frames.append(st.frames - f0)
            fed.append(st.bytes_in - b0)
        assert st.short == 16384 and st.rejected == 16384       # every garbage frame examined
        assert max(frames) <= P.FEED_FRAMES and max(fed) <= P.FEED_BYTES
        assert d.link.budget_reads >= 16384 // P.FEED_FRAMES // 2 and d.link.states >= states0 + 5
    finally:
        d.close()
        peer.close()


def _fake_peer(answer):
    """A raw pty whose far end runs answer(data) -> bytes on everything the host sends."""
    import tty
    master, slave = os.openpty()
    tty.setraw(slave)
    stop = threading.Event()

    def serve():
        import select
        while not stop.is_set():
            r, _, _ = select.select([master], [], [], 0.01)
            if r:
                try:
                    data = os.read(master, 4096)
                except OSError:
                    return
                out = answer(data)
                if out:
                    os.write(master, out)
    t = threading.Thread(target=serve, daemon=True)
    t.start()

    def close():
        stop.set()
        t.join(1)
        os.close(master)
        os.close(slave)
    return os.ttyname(slave), close


def test_a_port_that_echoes_its_input_is_refused_naming_the_echo():
    path, close = _fake_peer(lambda data: data)        # a loopback: our own Hello comes back
    try:
        d = SerialDriver(path, hello_timeout_s=0.5)
        with pytest.raises(DriverOpenError, match="role 'host', not 'hub'.*echoes"):
            d.open()
        assert d.link.refused_hellos == 1 and not d.connected
    finally:
        close()


@pytest.mark.parametrize("hello, words", [
    (P.Hello(role="hub", watchdog_ms=0), "watchdog of 0 ms"),
    (P.Hello(role="hub", watchdog_ms=5000), "watchdog of 5000 ms"),
    (P.Hello(role="hub", watchdog_ms=100, n_joints=8), "with 8 joints"),
])
def test_a_hub_without_a_usable_watchdog_or_layout_is_refused(hello, words):
    path, close = _fake_peer(lambda data: P.encode(hello, 0))
    try:
        with pytest.raises(DriverOpenError, match=words):
            SerialDriver(path, hello_timeout_s=0.5).open()
    finally:
        close()


def test_a_hello_mid_session_is_checked_again(hub):
    d = SerialDriver(hub.link_path, read_timeout_s=0.1).open()
    try:
        d.arm()
        d.read()
        # something that is not the hub speaks on the line (the emulator's end of the pty)
        hub.emu.serial.link.write(P.encode(P.Hello(role="host", info="not a hub"), 7))
        with pytest.raises(DriverDisconnected, match="Hello mid-session refused: .*role 'host'"):
            for _ in range(50):
                d.read()
        assert d.link.refused_hellos == 1 and not d.armed
    finally:
        d.close()


def test_a_hub_whose_samples_stop_advancing_gives_stale_readings(hub):
    """New frames keep coming but carry the same sample time (the hub's sensor loop froze):
    after the freshness limit every reading carries Fault.STALE."""
    d = SerialDriver(hub.link_path, read_timeout_s=0.1, imu_stale_s=0.03, foot_stale_s=0.05).open()
    try:
        s = d.read()
        assert not s.faults & Fault.STALE
        core = hub.core
        live = core.state
        frozen_t = live().t_s

        def frozen():
            st = live()
            st.t_s = frozen_t
            return st
        core.state = frozen
        t0 = time.perf_counter()
        first_stale = None
        while time.perf_counter() - t0 < 0.3:
            s = d.read()
            if s.faults & Fault.STALE and first_stale is None:
                first_stale = time.perf_counter() - t0
        assert first_stale is not None and 0.02 < first_stale < 0.1, first_stale
        assert s.faults & Fault.STALE and d.health.stale_readings > 5
        core.state = live
        assert wait_for(lambda: not d.read().faults & Fault.STALE, 0.5)
    finally:
        d.close()


def test_a_stalled_host_leaves_run_on_the_tick_that_reads_the_hub_fault(hub):
    """The host's loop stalls 0.3 s (a GC pause, a starved core): the hub's 100 ms watchdog
    latches. The tick that reads its report takes the supervisor out of run, for good; the
    driver sends nothing more until an explicit arm()."""
    d = SerialDriver(hub.link_path, read_timeout_s=0.05).open()

    sup, loop = hold_loop(d)
    ticks = []

    def on_tick(i, state, cmd):
        seen = state is not None and bool(state.faults & Fault.WATCHDOG)
        ticks.append((d.link.fault_reports, seen, sup.mode))
        if i == 60:
            time.sleep(0.3)                     # the stall
    loop.on_tick = on_tick
    try:
        loop.prepare()                          # the gc work before the arm, as serve does
        d.arm()
        loop.run(0.9)
        assert len(hub.core.trips) == 1 and hub.core.faults & Fault.WATCHDOG
        first = next(k for k, (reports, seen, _) in enumerate(ticks) if reports or seen)
        # the stall's backlog is decoded P.FEED_FRAMES frames per read, so the report is read on
        # the first tick after the stall or within the next two
        assert 61 <= first <= 63, first
        assert all(mode == Mode.RUN for _, _, mode in ticks[:first])
        assert all(mode == Mode.LIMP for _, _, mode in ticks[first:])
        assert sup.latched & Fault.WATCHDOG and "WATCHDOG" in sup.reason
        assert d.health.firmware_faults == 1 and not d.armed and d.latched & Fault.WATCHDOG
        n = hub.core.commands
        assert d.link.commands_suppressed >= len(ticks) - first - 1
        s = d.read()
        assert s.faults & Fault.WATCHDOG and s.faults & Fault.DISARMED
        d.arm()                                 # the explicit re-arm clears it
        assert not d.read().faults & (Fault.WATCHDOG | Fault.DISARMED) and not d.latched
        assert hub.core.commands == n
    finally:
        d.close()
