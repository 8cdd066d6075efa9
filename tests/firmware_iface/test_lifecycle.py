import os
import subprocess
import sys
import time

import pytest

CHILD = """
import multiprocessing as mp, os, sys, time
from firmware_iface.lifecycle import die_with_parent

def helper(flag):
    flag.value = int(die_with_parent())
    time.sleep(30)

if __name__ == "__main__":
    ctx = mp.get_context("spawn")
    flag = ctx.Value("i", -1)
    p = ctx.Process(target=helper, args=(flag,), daemon=True)
    p.start()
    while flag.value < 0:
        time.sleep(0.01)
    print(p.pid, flag.value, flush=True)
    os._exit(0)          # the controller dies without any clean-up
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_a_helper_process_ends_when_its_parent_is_killed(tmp_path):
    script = tmp_path / "parent.py"
    script.write_text(CHILD)
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=60,
                         cwd=os.getcwd(), env={**os.environ, "PYTHONPATH": os.getcwd()})
    pid, armed = (int(v) for v in out.stdout.split())
    assert armed == 1
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    else:
        os.kill(pid, 9)
        pytest.fail("the helper outlived its parent by more than 5 s")

