import sys
import textwrap

import pytest

from runtime import warmup
from runtime.commands.serve import EXIT_WARMUP, Service
from runtime.sdnotify import Notifier

KERNELS = textwrap.dedent("""
    import numba
    import numpy as np

    @numba.njit(cache=True)
    def total(a):
        s = 0.0
        for x in a:
            s += x
        return s

    def warmup():
        total(np.zeros(4))
""")


@pytest.fixture
def kernel_module(tmp_path, monkeypatch):
    (tmp_path / "rockstep_test_kernels.py").write_text(KERNELS)
    (tmp_path / "rockstep_test_broken.py").write_text("def warmup():\n    raise TypeError('bad dtype')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    yield
    for name in ("rockstep_test_kernels", "rockstep_test_broken"):
        sys.modules.pop(name, None)


def test_registry_is_importable_today():
    assert set(warmup.warm_all()) == set(warmup.KERNEL_MODULES)


def test_warm_all_compiles_before_use(kernel_module, caplog):
    caplog.set_level("INFO", logger="runtime.warmup")
    took = warmup.warm_all(("rockstep_test_kernels",))
    assert set(took) == {"rockstep_test_kernels"} and took["rockstep_test_kernels"] > 0
    import rockstep_test_kernels as k
    assert len(k.total.signatures) == 1       # compiled for float64 arrays: no JIT in the loop
    assert "warm-up: 1 kernel module(s) ready" in caplog.text


def test_a_kernel_compiled_after_the_warm_up_is_named(kernel_module, caplog):
    import numpy as np
    warmup.warm_all(("rockstep_test_kernels",))
    import rockstep_test_kernels as k
    watch = warmup.JitWatch("test loop", packages=("rockstep_test_kernels",))
    k.total(np.ones(3))                       # the warm-up's type: nothing compiles
    assert watch.check() == []
    k.total(np.ones(3, dtype=np.int64))       # a type the warm-up did not pass
    assert watch.check() == ["rockstep_test_kernels.total"]
    assert watch.check() == [] and watch.compiled == ["rockstep_test_kernels.total"]
    assert "test loop: numba compiled rockstep_test_kernels.total after the warm-up" in caplog.text


def test_missing_or_failing_module_is_an_error(kernel_module):
    with pytest.raises(warmup.WarmupError, match="rockstep_no_such_module"):
        warmup.warm_all(("rockstep_no_such_module",))
    with pytest.raises(warmup.WarmupError, match="bad dtype"):
        warmup.warm_all(("rockstep_test_broken",))


def test_serve_exits_on_warmup_failure_before_opening_the_driver(kernel_module, monkeypatch, tmp_path):
    monkeypatch.setattr(warmup, "KERNEL_MODULES", ("rockstep_test_broken",))
    import runtime.app as app
    monkeypatch.setattr(app, "build_rig", lambda cfg: pytest.fail("driver opened after a failed warm-up"))
    cfg = tmp_path / "c.toml"
    cfg.write_text("[service]\nrt_priority = 0\nmlock = false\nloop_cpu = -1\nworker_cpu = -1\n")
    assert Service(Notifier(None)).run(str(cfg)) == EXIT_WARMUP
