import numpy as np

from runtime.scheduler import CaptureScheduler


def drive(sched, stable_fn, free_fn, duration_s=10.0, rate_hz=500.0):
    shots = []
    for k in range(int(duration_s * rate_hz)):
        t = k / rate_hz
        if sched.should_capture(t, stable_fn(t), free_fn(t)):
            sched.captured(t)
            shots.append(t)
    return np.array(shots)


def test_only_stable_phases_and_at_most_2hz():
    # a crawl-like stability pattern: stable 0.3 s out of every 0.7 s
    stable = lambda t: (t % 0.7) < 0.3  # noqa: E731
    shots = drive(CaptureScheduler(0.5), stable, lambda t: True)
    assert len(shots) > 8
    assert all(stable(t) for t in shots)
    assert np.diff(shots).min() >= 0.5 - 1e-9      # never faster than 2 Hz


def test_never_when_unstable():
    s = CaptureScheduler(0.5)
    shots = drive(s, lambda t: False, lambda t: True, duration_s=2.0)
    assert shots.size == 0 and s.stats.skipped_unstable > 0


def test_waits_for_a_free_worker():
    s = CaptureScheduler(0.5)
    shots = drive(s, lambda t: True, lambda t: t > 1.234, duration_s=3.0)
    assert shots[0] >= 1.234 and s.stats.skipped_busy > 0
    assert np.allclose(np.diff(shots), 0.5, atol=0.0021)
