"""`rockstep map --sim`: the depth cache reproduces a run, the pictures, --one-step reports per-frame
errors."""
import cv2
import numpy as np

from runtime import config
from runtime.commands.map import map_sim, write_artefacts


def test_depth_cache_reproduces_the_run_and_one_step_reports(tmp_path, monkeypatch):
    monkeypatch.setenv("ROCKSTEP_CACHE", str(tmp_path))
    cfg = config.override(config.load(None), sim__terrain="rocks", sim__terrain_seed=1,
                          camera__stereo="ideal")
    kw = dict(drift_seed=1, length_m=0.1, progress=False, depth_cache=True)
    first, art = map_sim(cfg, **kw)
    # the figures (matplotlib): the truth above the map, and the paths over the map above their
    # error plot, each a PNG of a readable size
    (tmp_path / "out").mkdir()
    write_artefacts(tmp_path / "out", first, art)
    for name in ("map.png", "paths.png"):
        img = cv2.imread(str(tmp_path / "out" / name))
        assert img is not None and 600 <= img.shape[1] <= 1600 and 400 <= img.shape[0] <= 1600, name
        assert 20_000 < (tmp_path / "out" / name).stat().st_size < 1_000_000, name
        assert img.std() > 20, name                          # a picture, not a blank page
    files = list((tmp_path / "map-depth").glob("*.npy"))
    left = [f for f in files if f.stem.endswith("-left")]
    # each frame's depth and, for visual odometry, its left image
    assert first["depth_cache_hits"] == 0 and len(files) - len(left) == len(left) == first["frames"] == 6
    assert first["visual_odometry"]["used"] == 5
    again, _ = map_sim(cfg, **kw)
    assert again["depth_cache_hits"] == 6
    assert again["pose"] == first["pose"] and again["map"] == first["map"]
    # without visual odometry the depth alone is a hit
    plain, _ = map_sim(cfg, **kw, visual_odometry=False)
    assert plain["depth_cache_hits"] == 6 and plain["visual_odometry"] is None
    # another camera setting is another key, not a stale hit
    other, _ = map_sim(config.override(cfg, perception__stereo_block_size=7), **kw)
    assert other["depth_cache_hits"] == 0
    one, art = map_sim(cfg, **dict(kw, drift_seed=0), one_step=True)
    e = one["one_step"]
    assert e["frames"] >= 4 and e["yaw_rms_deg"] < 0.2 and e["xy_rms_m"] < 0.002
    assert np.allclose(art["run"].dead_reckoning, art["run"].true)
