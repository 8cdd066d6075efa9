"""Hardware-in-loop over CAN: the stand-up through CanDriver and the emulated MIT-mode actuator
nodes, foot sensors and IMU on python-can's virtual bus, in lockstep with the physics."""
import uuid

import numpy as np
import pytest

can = pytest.importorskip("can")

from runtime import app, config  # noqa: E402
from runtime.clock import SimClock  # noqa: E402
from runtime.loop import ControlLoop  # noqa: E402


def test_stand_up_through_can_driver_and_emulated_nodes():
    cfg = config.override(config.load(None), control__hold_s=0.5, control__sit_s=1.0,
                          driver__kind="can", driver__can_interface="virtual",
                          driver__can_channel=f"hil-{uuid.uuid4().hex[:8]}")
    bus = can.Bus(interface="virtual", channel=cfg.driver.can_channel)
    emu = app.build_emulator(cfg, serial=False, can_bus=bus)
    clock = SimClock(1.0 / cfg.loop.rate_hz, emu.advance)
    driver = app.build_driver(cfg, clock)
    try:
        driver.open()
        clock.sleep_until(clock.period_s)        # the nodes answer the opening exit-motor-mode
        driver.arm()
        controller = app.build_standup(cfg)
        sup = app.build_supervisor(cfg, driver)
        heights, errors = [], []

        def on_tick(i, state, cmd):
            if controller.phase == "hold" and state is not None:
                errors.append(float(np.abs(state.q - cmd.q).max()))
                heights.append(float(emu.world.base_pose().pos[2]))   # evaluation only

        loop = ControlLoop(clock, driver, controller, sup, cfg.loop.rate_hz, 1 << 14,
                           on_tick=on_tick)
        loop.run(controller.duration_s + 0.1)
        assert controller.done and sup.mode.value == "run"
        assert loop.read_timeouts == 0 and loop.driver_errors == 0
        assert np.median(heights) == pytest.approx(cfg.gait.body_height_m, abs=0.01)
        assert max(errors) < 0.02                # 16-bit position, 12-bit gains and torque
        assert driver.health.rejected_commands == 0 and driver.health.bad_readings == 0
        b = driver.bus_stats
        assert b.replies == 12 * (loop.ticks + 1) and b.error_frames == b.malformed == 0
        # one command per cycle; the last tick's frames are never stepped
        assert emu.core.trips == [] and emu.core.commands == loop.ticks - 1
    finally:
        driver.close()
        emu.close()
