"""Helpers shared by the benchmark scripts: what was run where, and peak memory of a call."""
from __future__ import annotations

import ctypes
import hashlib
import subprocess
import sys
from datetime import datetime, timezone
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]


def field(text, key, default="unknown"):
    """Value of the first 'key : value' line of text."""
    return next((line.split(":", 1)[1].strip() for line in text.splitlines() if line.strip().startswith(key)),
                default)


def git_head():
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO_ROOT,
                             capture_output=True, text=True, timeout=10)
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def extension_build():
    """Which build of the C++ extension is loaded (it may be rebuilt between runs)."""
    module = sys.modules.get("procrustes._C")
    path = Path(getattr(module, "__file__", "") or "")
    if not path.is_file():
        return None
    mtime = datetime.fromtimestamp(path.stat().st_mtime, tz=timezone.utc).isoformat(timespec="seconds")
    return f"{path.name}, modified {mtime}, sha256 {hashlib.sha256(path.read_bytes()).hexdigest()[:12]}"


# Peak memory: ru_maxrss is useless in a child process here (Linux carries the parent's peak
# across exec), so read VmHWM after resetting it through /proc/self/clear_refs.
def proc_status_bytes(key):
    """VmRSS (current) or VmHWM (peak since exec or the last reset) of this process, in bytes."""
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) * 1024 for line in f if line.startswith(key + ":"))


def reset_peak_rss():
    """Reset VmHWM to the current RSS (Linux >= 4.0); False where not permitted."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def malloc_trim():
    """Give free heap memory back to the system (glibc), so freed blocks cannot hide allocations."""
    try:
        return bool(ctypes.CDLL("libc.so.6").malloc_trim(0))
    except (OSError, AttributeError):
        return False


def peak_rss_growth_bytes(call):
    """Peak resident-set growth while `call()` runs (run it in a fresh process with
    MALLOC_MMAP_THRESHOLD_ fixed, so big tensors are not served from reused heap)."""
    import gc

    gc.collect()
    malloc_trim()
    reset_peak_rss()
    before = proc_status_bytes("VmRSS")
    call()
    return proc_status_bytes("VmHWM") - before


def run_environment(command, load_at_start, build_at_start, **extra):
    """What a results file records about the run: machine, versions, load, and the extension
    build (flagging a rebuild during the run). ``extra`` adds the script's own fields."""
    import os
    import platform

    import numpy as np
    import torch

    import procrustes

    cpuinfo = Path("/proc/cpuinfo")
    env = {
        "command": command,
        "cpu": field(cpuinfo.read_text(), "model name") if cpuinfo.exists() else platform.processor(),
        "os_cpu_count": os.cpu_count(),
        "aten_parallel_backend": field(torch.__config__.parallel_info(), "ATen parallel backend"),
        "load_average_1min_at_start": load_at_start,
        "load_average_1min_at_end": os.getloadavg()[0],
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "procrustes": procrustes.__version__,
        "procrustes_backend": procrustes.backend(),
        "procrustes_extension": build_at_start,
        "procrustes_extension_rebuilt_during_run": extension_build() != build_at_start,
    }
    env.update(extra)
    env["git_head"] = git_head()
    return env
