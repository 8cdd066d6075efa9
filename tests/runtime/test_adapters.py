"""The adapters from configuration to component parameters (runtime.assembly): every table names
real configuration keys and real parameters, sets every parameter that has no default of its own,
and a component's own default, where it keeps one for standalone use, is the configuration's
value (one value per parameter)."""
import dataclasses
import inspect
import math

import pytest

from runtime import app, assembly, config

CFG = config.load(None)


def _components():
    from control.crawl_params import CrawlParams
    from control.footholds import FootholdWeights
    from control.planner import PlannerParams
    from perception.clouds import CloudParams
    from perception.heightmap import FusionParams, MapperParams
    from perception.icp import IcpParams
    from perception.stereo import StereoParams
    # (name, class, table, the component's own defaults for the parameters the table sets)
    return [
        ("crawl", CrawlParams, assembly.CRAWL_PARAMS, None),
        ("planner", PlannerParams, assembly.PLANNER_PARAMS, PlannerParams()),
        ("foothold weights", FootholdWeights, assembly.FOOTHOLD_WEIGHTS, FootholdWeights()),
        ("clouds", CloudParams, assembly.CLOUD_PARAMS, CloudParams()),
        ("stereo", StereoParams, assembly.STEREO_PARAMS, StereoParams()),
        # the frame-to-map ICP: the mapper's defaults for it, not a general ICP's
        ("map ICP", IcpParams, assembly.ICP_PARAMS, MapperParams().icp),
        ("fusion", FusionParams, assembly.FUSION_PARAMS, MapperParams().fusion),
        ("mapper", MapperParams, assembly.MAPPER_PARAMS, MapperParams()),
    ]


# Standalone defaults in other packages that differ from the configuration the robot runs with
# ((component, parameter): (own default, configuration's)); none is left, and a new one is a
# second value of one parameter, to be settled in the component's own package.
KNOWN_DIFFERENT: dict = {}

COMPONENTS = _components()


@pytest.mark.parametrize("name, cls, table, own", COMPONENTS, ids=[c[0] for c in COMPONENTS])
def test_a_table_names_real_keys_and_parameters(name, cls, table, own):
    fields = {f.name for f in dataclasses.fields(cls)}
    assert set(table) <= fields, f"{name}: not parameters of {cls.__name__}: {set(table) - fields}"
    for src in table.values():
        if isinstance(src, str):
            section, key = src.split(".")
            assert key in {f.name for f in dataclasses.fields(config.SECTIONS[section])}, src


@pytest.mark.parametrize("name, cls, table, own", COMPONENTS, ids=[c[0] for c in COMPONENTS])
def test_a_table_sets_every_parameter_without_a_default(name, cls, table, own):
    required = {f.name for f in dataclasses.fields(cls)
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING}
    missing = required - set(table) - {"icp_enabled"}
    assert missing == set()


def _same(a, b) -> bool:
    if dataclasses.is_dataclass(a):
        return all(_same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    if isinstance(a, float) and isinstance(b, float):
        return math.isclose(a, b, rel_tol=1e-12)
    return a == b


@pytest.mark.parametrize("name, cls, table, own", COMPONENTS, ids=[c[0] for c in COMPONENTS])
def test_a_components_own_default_is_the_configurations(name, cls, table, own):
    if own is None:
        # no default of its own for what the configuration sets: declared once, in the config
        f = {f.name: f for f in dataclasses.fields(cls)}
        assert all(f[n].default is dataclasses.MISSING for n in table)
        return
    built = assembly.adapt(cls, table, CFG, **({"icp_enabled": True} if name == "mapper" else {}))
    differ = {}
    for n in table:
        if not _same(getattr(own, n), getattr(built, n)):
            differ[n] = (getattr(own, n), getattr(built, n))
    expected = {n: v for (c, n), v in KNOWN_DIFFERENT.items() if c == name}
    assert differ.keys() == expected.keys(), f"{name}: own default != configuration's: {differ}"
    for n, (own_v, cfg_v) in expected.items():
        assert _same(differ[n][0], own_v) and _same(differ[n][1], cfg_v)


def test_the_crawl_runs_with_the_configured_gait():
    p = assembly.crawl_params(config.override(CFG, gait__swing_s=0.3, gait__max_roll_deg=10.0))
    assert p.swing_s == 0.3 and p.max_roll_rad == pytest.approx(math.radians(10.0))
    assert assembly.crawl_params(CFG).swing_s == CFG.gait.swing_s


def test_the_crawls_parameters_are_named_as_their_configuration_keys():
    # one name per parameter from the config file to the crawl (a unit conversion aside)
    renamed = {n: src for n, src in assembly.CRAWL_PARAMS.items()
               if isinstance(src, str) and n != src.split(".")[1]}
    assert renamed == {}
    p = assembly.crawl_params(config.override(CFG, gait__step_height_m=0.031, gait__lift_wait_s=0.7,
                                              planner__stability_margin_m=0.017))
    assert (p.step_height_m, p.lift_wait_s, p.stability_margin_m) == (0.031, 0.7, 0.017)


# a [perception] key names its part with a prefix that its component's field drops
KEY_PREFIXES = ("icp_", "stereo_", "fusion_")


@pytest.mark.parametrize("name, cls, table, own", COMPONENTS, ids=[c[0] for c in COMPONENTS])
def test_a_parameter_keeps_its_configuration_keys_name(name, cls, table, own):
    # one name per parameter from the config file to the component (a unit conversion aside)
    renamed = {}
    for field, src in table.items():
        if not isinstance(src, str):
            continue
        key = src.split(".")[1]
        if field != key and not any(key == pre + field for pre in KEY_PREFIXES):
            renamed[field] = src
    assert renamed == {}, f"{name}: fields named unlike their configuration keys: {renamed}"


def test_the_no_fill_ablation_leaves_unknown_cells_out_of_the_foothold_features():
    assert not assembly.foothold_weights(CFG).ignore_missing
    assert assembly.foothold_weights(config.override(CFG, perception__mode="no-fill")).ignore_missing


def test_the_robots_map_counts_frames_as_configured():
    from perception.worker import OnboardPipeline
    from runtime.perception_proc import MapSpec
    kw = assembly.pipeline_kwargs(config.override(CFG, perception__map_min_count=5), None)
    assert kw["min_count"] == 5
    kw = {**kw, "fill": False}
    assert OnboardPipeline(MapSpec((40, 40), 0.01, (0.0, 0.0)), **kw).map.min_count == 5
    assert assembly.pipeline_kwargs(CFG, None)["min_count"] == CFG.perception.map_min_count


def _keyword_defaults(fn) -> dict:
    return {n: p.default for n, p in inspect.signature(fn).parameters.items()
            if p.default is not inspect.Parameter.empty}


def test_the_drivers_defaults_are_the_configurations():
    """The drivers' keyword defaults (their standalone use: tests, benches) are [driver]'s."""
    from firmware_iface.can_driver import CanDriver
    from firmware_iface.serial_driver import SerialDriver
    d = CFG.driver
    serial = _keyword_defaults(SerialDriver.__init__)
    for key in ("baud", "read_timeout_s", "reconnect_s", "hello_timeout_s", "imu_stale_s",
                "foot_stale_s"):
        assert serial[key] == getattr(d, key), key
    can = _keyword_defaults(CanDriver.__init__)
    assert (can["interface"], can["channel"]) == (d.can_interface, d.can_channel)
    for key in ("read_timeout_s", "reconnect_s", "imu_stale_s", "foot_stale_s"):
        assert can[key] == getattr(d, key), key
    ids = app.can_ids(CFG)
    from firmware_iface.can_protocol import CanIds, MitRanges
    assert ids == CanIds() and app.mit_ranges(CFG) == MitRanges()


def test_the_simulators_defaults_are_the_configurations():
    from sim_backend.firmware_emu import FirmwareCore, SerialFirmware
    from sim_backend.world import SimWorld
    s, d = CFG.sim, CFG.driver
    world = _keyword_defaults(SimWorld.__init__)
    for key in ("physics_hz", "friction", "rotor_inertia_kgm2", "gui"):
        assert world[key] == getattr(s, key), key
    core = _keyword_defaults(FirmwareCore.__init__)
    for key in ("watchdog_s", "fault_action", "damping_kd"):
        assert core[key] == getattr(d, key), key
    # the emulator's state stream rate has no default of its own: [driver] telemetry_hz
    assert "telemetry_hz" not in _keyword_defaults(SerialFirmware.__init__)
