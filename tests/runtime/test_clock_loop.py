import time

import numpy as np

from firmware_iface import Fault, JointCommand, RobotDriver, RobotState
from firmware_iface.messages import N_JOINTS, JointLimits
from runtime.clock import SimClock, WallClock
from runtime.loop import ControlLoop
from runtime.safety import Mode, Supervisor


def test_simclock_period_is_exact():
    advanced = []
    period = 1.0 / 500.0
    clock = SimClock(period, advanced.append)
    for k in range(1, 5001):
        clock.sleep_until(k * period)
    assert clock.now() == 5000 * period
    assert len(advanced) == 5000
    assert all(dt == period for dt in advanced)           # every tick is exactly one period


def test_wallclock_meets_absolute_deadlines():
    clock = WallClock(spin_s=0.0005)
    t0 = clock.now()
    late = []
    for k in range(1, 51):
        d = t0 + k * 0.002
        clock.sleep_until(d)
        late.append(clock.now() - d)
    assert min(late) >= 0.0          # never early
    # absolute deadlines: total elapsed tracks k * period, no drift accumulates
    assert clock.now() - t0 < 50 * 0.002 + 0.5    # loose: the machine is shared


class ScriptedDriver(RobotDriver):
    def __init__(self, readings):
        super().__init__(read_timeout_s=0.01)
        self.readings = list(readings)
        self.sent = []

    def _open(self):
        pass

    def _close(self):
        pass

    def _read(self, timeout_s):
        return self.readings.pop(0) if self.readings else RobotState()

    def _write(self, cmd):
        self.sent.append(cmd)


class NaNController:
    """A broken controller: emits NaN setpoints after a few ticks."""

    done = False

    def __init__(self):
        self.n = 0

    def step(self, state, t_s):
        self.n += 1
        q = np.full(N_JOINTS, np.nan if self.n > 3 else 0.0)
        return JointCommand(q=q, kp=np.full(N_JOINTS, 5.0), kd=np.full(N_JOINTS, 0.2))


class HoldController:
    done = False

    def step(self, state, t_s):
        return JointCommand(q=np.zeros(N_JOINTS), kp=np.full(N_JOINTS, 5.0),
                            kd=np.full(N_JOINTS, 0.2))


def make_loop(driver, controller, ticks_hold=5):
    sup = Supervisor(JointLimits.littledog(), max_tilt_rad=0.6, hold_ticks=ticks_hold)
    clock = SimClock(1.0 / 500.0)
    return ControlLoop(clock, driver.open(), controller, sup, 500.0, 4096), sup


def test_bad_reading_holds_then_limps_and_never_sends_nan():
    bad = []
    for _ in range(20):
        s = RobotState()
        s.q[2] = np.nan
        bad.append(s)
    drv = ScriptedDriver([RobotState()] * 3 + bad)
    loop, sup = make_loop(drv, HoldController(), ticks_hold=5)
    loop.run(duration_s=23 / 500)
    assert all(np.isfinite(c.q).all() and np.isfinite(c.tau_ff).all() for c in drv.sent)
    hold_cmds = drv.sent[3:8]
    assert all((c.kp > 0).all() for c in hold_cmds)            # safe hold first
    assert (drv.sent[-1].kp == 0).all() and sup.mode == Mode.LIMP   # then limp, latched
    assert drv.health.bad_readings == 20


def test_nan_command_from_controller_is_caught_and_replaced():
    drv = ScriptedDriver([])
    loop, sup = make_loop(drv, NaNController())
    loop.run(duration_s=10 / 500)
    assert len(drv.sent) == 10
    assert drv.health.rejected_commands >= 1
    assert all(np.isfinite(c.q).all() for c in drv.sent)
    assert sup.mode == Mode.LIMP


def test_fall_goes_limp():
    tilted = RobotState()
    a = np.radians(60) / 2
    tilted.imu_quat_xyzw = np.array([np.sin(a), 0, 0, np.cos(a)])
    drv = ScriptedDriver([RobotState(), tilted])
    loop, sup = make_loop(drv, HoldController())
    loop.run(duration_s=3 / 500)
    assert sup.mode == Mode.LIMP and "tilt" in sup.reason
    assert (drv.sent[-1].kp == 0).all()


def test_a_latched_firmware_fault_goes_limp_in_the_same_tick_and_for_good():
    """A watchdog latch in the hub's state takes the supervisor out of run on the tick that reads
    it; good readings afterwards (a hub re-armed behind its back) never bring it back."""
    from firmware_iface.messages import Fault
    tripped = RobotState(faults=Fault.WATCHDOG | Fault.DISARMED)
    drv = ScriptedDriver([RobotState()] * 3 + [tripped] + [RobotState()] * 20)
    loop, sup = make_loop(drv, HoldController(), ticks_hold=5)
    modes = []
    loop.on_tick = lambda i, state, cmd: modes.append(sup.mode)
    loop.run(duration_s=24 / 500)
    assert modes[:3] == [Mode.RUN] * 3 and set(modes[3:]) == {Mode.LIMP}
    assert sup.latched == Fault.WATCHDOG | Fault.DISARMED and "WATCHDOG|DISARMED" in sup.reason
    assert all((c.kp == 0).all() and (c.tau_ff == 0).all() for c in drv.sent[3:])


def test_a_stale_sensor_holds_then_limps():
    from firmware_iface.messages import Fault
    stale = [RobotState(faults=Fault.STALE) for _ in range(20)]
    drv = ScriptedDriver([RobotState()] * 3 + stale)
    loop, sup = make_loop(drv, HoldController(), ticks_hold=5)
    modes = []
    loop.on_tick = lambda i, state, cmd: modes.append(sup.mode)
    loop.run(duration_s=23 / 500)
    assert modes[3:8] == [Mode.HOLD] * 5 and modes[8] == Mode.LIMP == modes[-1]
    assert "stale" in sup.reason and not sup.latched


def test_loop_stats_count_ticks():
    drv = ScriptedDriver([])
    loop, _ = make_loop(drv, HoldController())
    stats = loop.run(duration_s=0.2)
    s = stats.summary()
    assert s["ticks"] == 100 and s["missed"] == 0 and s["lateness_p99_s"] == 0.0
    assert s["compute_p50_s"] > 0


def test_driver_errors_are_rate_limited_in_the_log(caplog):
    import logging

    from firmware_iface import DriverDisconnected

    class Unplugged(ScriptedDriver):
        def _read(self, timeout_s):
            raise DriverDisconnected("pty closed")

    drv = Unplugged([])
    loop, sup = make_loop(drv, HoldController())
    with caplog.at_level(logging.ERROR, logger="runtime.loop"):
        loop.run(duration_s=200 / 500)
    lines = [r for r in caplog.records if "driver read failed" in r.getMessage()]
    assert loop.driver_errors == 200
    assert 1 <= len(lines) <= 2          # lockstep: 0.4 s of sim time is a few ms of wall time
    assert sup.mode.value == "limp" and all(np.isfinite(c.q).all() for c in drv.sent)


class SlowEveryTenth(HoldController):
    """A controller whose every 10th step takes 12 ms longer."""
    n = 0

    def step(self, state, t_s):
        self.n += 1
        if self.n % 10 == 5:
            time.sleep(0.012)
        return super().step(state, t_s)


def test_missed_deadlines_are_attributed_to_the_part_of_the_tick_that_overran():
    """Wall clock, 200 Hz: every 10th controller step takes 12 ms, every 15th hook call 12 ms,
    and the idle hook (a simulator's catch-up) overruns its deadline by 12 ms once in 20 ticks."""
    calls = {"idle": 0, "hook": 0}

    def idle(deadline_s):
        calls["idle"] += 1
        if calls["idle"] % 20 == 7:
            while time.perf_counter() < deadline_s + 0.012:
                pass

    def hook(i, state, cmd):
        calls["hook"] += 1
        if calls["hook"] % 15 == 3:
            time.sleep(0.012)

    sup = Supervisor(JointLimits.littledog(), max_tilt_rad=0.6, hold_ticks=5)
    loop = ControlLoop(WallClock(spin_s=0.0005, idle=idle), ScriptedDriver([]).open(),
                       SlowEveryTenth(), sup, 200.0, 4096, on_tick=hook)
    s = loop.run(duration_s=0.6).summary()
    mb = s["missed_by"]
    by = {k: v["ticks"] for k, v in mb["by_cause"].items()}
    assert mb["missed"] == s["missed"] > 0
    # 12 controller, 8 hook, 6 catch-up overruns planned; a loaded machine adds wake-ups
    assert by["compute"] >= 8 and by["hook"] >= 5 and by["catch-up"] >= 4, by
    assert by["read"] == 0 and by["write"] == 0, by
    assert set(mb["median_s"]) == set(by)


def test_traced_misses_name_what_the_other_threads_ran():
    import threading

    stop = threading.Event()

    def busy_helper():
        while not stop.is_set():
            sum(range(2000))

    helper = threading.Thread(target=busy_helper, name="helper", daemon=True)
    helper.start()
    sup = Supervisor(JointLimits.littledog(), max_tilt_rad=0.6, hold_ticks=5)
    loop = ControlLoop(WallClock(spin_s=0.0005), ScriptedDriver([]).open(), SlowEveryTenth(), sup,
                       200.0, 4096)
    loop.trace_misses = True
    try:
        s = loop.run(duration_s=0.3).summary()
    finally:
        stop.set()
        helper.join()
    seen = s["missed_by"]["other_threads"]
    assert any(o["thread"] == "helper" and o["where"].endswith(":busy_helper") for o in seen), seen
    assert sum(o["ticks"] for o in seen if o["thread"] == "helper") >= 5


class BurnOrSleep(HoldController):
    """Every 10th step burns 5 ms of CPU, every 10th (others) sleeps 5 ms: only the burn is the
    tick's own CPU time. Each step also leaves 300 cyclic objects for the collector."""
    n = 0

    def step(self, state, t_s):
        import gc
        self.n += 1
        for _ in range(300):
            a = []
            a.append(a)
        if self.n % 10 == 3:
            t = time.thread_time()
            while time.thread_time() - t < 0.005:
                pass
        elif self.n % 10 == 7:
            time.sleep(0.005)
        self.gc_enabled = getattr(self, "gc_enabled", 0) + gc.isenabled()
        return super().step(state, t_s)


def test_tick_cpu_counts_own_cpu_over_a_period_and_collects_garbage_between_ticks():
    import gc
    ctl = BurnOrSleep()
    loop, _ = make_loop(ScriptedDriver([]), ctl)
    was = gc.isenabled()
    s = loop.run(duration_s=0.2).summary()         # 100 lockstep ticks at 500 Hz
    assert s["ticks"] == 100
    # the 10 burns, and the sleeps are not CPU; thread time is not free of load on a shared
    # machine (two hardware threads share a core), so an ordinary tick may pass 2 ms once or twice
    burns = [o for o in s["over_period"] if o["cpu_s"] >= 0.005]
    assert len(burns) == 10 and s["ticks_over_period"] <= 12
    assert all(o["cpu_to_command_s"] >= 0.005 and o["compute"] >= 0.005 for o in burns)
    assert s["tick_cpu_max_s"] >= 0.005 > s["tick_cpu_p50_s"]
    # 30 000 cyclic objects: young collections after the hook, none automatic inside a step
    assert ctl.gc_enabled == 0 and gc.isenabled() == was
    assert s["gc_young"] >= 30 and s["gc_max_s"] > 0
