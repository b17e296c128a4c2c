"""The extensions' build lock: a build killed mid-way must not hang every later load."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import warnings

import pytest

from torchsph.extensions import INTERACTIONS, NEIGHBORS, build_directory, build_lock

HOLD = """
import sys, time, pathlib
from torchsph.extensions import build_lock
with build_lock(pathlib.Path(sys.argv[1])):
    print("held", flush=True)
    time.sleep(600)
"""


def _holder(bdir):
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(bdir)], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "held"
    return p


@pytest.mark.skipif(os.name != "posix", reason="fcntl locks")
def test_stale_torch_lock_is_removed_and_the_cached_extensions_load():
    """A ``lock`` file left in the build directory (what a killed torch JIT build leaves, and what
    makes torch.utils.cpp_extension.load wait forever) is removed, and both CPU extensions load."""
    bdirs = [build_directory(ext, cuda=False) for ext in (NEIGHBORS, INTERACTIONS)]
    code = ("import warnings, sys\nwarnings.simplefilter('always')\n"
            "from torchsph import cuda_ext, fused\n"
            "with warnings.catch_warnings(record=True) as w:\n"
            "    cuda_ext.load(cpu_only=True); fused.load(cuda=False)\n"
            "print('stale' if any('stale build lock' in str(x.message) for x in w) else 'none')\n")
    for bdir in bdirs:
        (bdir / "lock").touch()
    try:
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    finally:
        for bdir in bdirs:
            (bdir / "lock").unlink(missing_ok=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[-1] == "stale"
    assert not any((bdir / "lock").exists() for bdir in bdirs)


@pytest.mark.skipif(os.name != "posix", reason="fcntl locks")
def test_a_killed_holder_releases_the_lock(tmp_path):
    p = _holder(tmp_path)
    os.kill(p.pid, signal.SIGKILL)
    p.wait(timeout=10)
    t0 = time.monotonic()
    with build_lock(tmp_path, timeout_s=10):
        pass
    assert time.monotonic() - t0 < 5


@pytest.mark.skipif(os.name != "posix", reason="fcntl locks")
def test_waiting_on_a_live_holder_gives_up_with_an_error(tmp_path):
    p = _holder(tmp_path)
    try:
        with pytest.raises(RuntimeError, match="another process building"):
            with build_lock(tmp_path, timeout_s=0.5):
                pass
    finally:
        p.kill()
        p.wait(timeout=10)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing stale here: no warning
        with build_lock(tmp_path, timeout_s=5):
            pass
