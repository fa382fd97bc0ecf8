"""What every benchmark script shares: one timing policy, one environment record, one results
writer, and the child process that measures peak memory. A script keeps only its grid, its
baselines and its targets; its inputs come from ``procrustes.testing``.

Timing policy (:func:`time_call`)
---------------------------------
1. ``warmup`` calls (default 1, at least 1), timed; the last one's duration ``d`` sizes an inner loop of
   ``ceil(min_repeat_s / d)`` calls (at least 1), so one repeat lasts at least ``min_repeat_s``.
2. With ``budget_s``: a warm-up call longer than the budget is the only sample (not repeated).
3. With ``long_call_repeats`` (``((threshold_s, n), ...)``, e.g. :data:`LONG_CALL_REPEATS`):
   calls longer than a threshold get at most n repeats (the first threshold that matches).
4. ``repeats`` repeats of the inner loop, each one sample = its elapsed time / inner loops;
   with ``budget_s`` the repeats stop once their total passes the budget.
5. Reported: the median sample (``Timing.median_s``) and the spread (slowest / fastest sample;
   above :data:`NOISY_SPREAD` the tables flag the number with †: likely interference).

Clock: ``time.perf_counter`` on the CPU (``cpu_time=True``: ``time.process_time``, the process's
CPU time, which leaves out the time another process holds the core on a shared machine, though
not the slowdown from sharing caches and memory bandwidth); with a CUDA ``device``, CUDA events recorded around
each repeat, after a ``torch.cuda.synchronize()`` (and after the warm-up), so a sample is GPU
time of the whole inner loop. Threads: :func:`using_threads` (``torch.set_num_threads``, then
restored); :data:`DEFAULT_THREADS` is torch's default, read when this module is imported.

Environment record (:class:`Run`)
---------------------------------
``run = Run()`` at the start of a run notes the time, the 1-minute load average and the loaded
extension build; ``run.environment(**extra)`` at the end records the command, CPU, cores, ATen
parallel backend, load average at start and end, platform, Python, torch, numpy, procrustes
and its backend, the extension build (file, mtime, sha256 prefix), whether the extension file
changed on disk during the run, CUDA device (when there is one), the script's ``extra`` fields
and the git head.

Results (:func:`write_results`)
-------------------------------
``benchmarks/results/<stem>.md`` and ``<stem>.json`` (plus any figures), unless ``--no-write``;
the JSON also to ``--json PATH``.

Memory (:func:`run_memory_child`, :func:`measure_peak`)
-------------------------------------------------------
A script re-runs itself as ``script --memory-child SPEC`` in a fresh process (with
``MALLOC_MMAP_THRESHOLD_=65536``, so glibc serves every large tensor by its own mmap and cannot
hide an allocation in heap memory freed earlier); the child calls :func:`measure_peak`, which
collects garbage, returns free heap to the system (``malloc_trim(0)``), resets the kernel's
peak-RSS mark (``/proc/self/clear_refs``), runs the call once and reports the peak RSS
(``VmHWM``) minus the RSS just before it. ``ru_maxrss`` is recorded but not used: Linux carries
the parent's peak across exec into it.
"""
from __future__ import annotations

import argparse
import contextlib
import ctypes
import gc
import hashlib
import json
import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Optional

REPO_ROOT = Path(__file__).resolve().parents[1]
RESULTS_DIR = REPO_ROOT / "benchmarks" / "results"
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))  # benchmark the in-tree package (built in place)

import torch  # noqa: E402

DEFAULT_THREADS = torch.get_num_threads()  # "all threads": torch's default, before a script changes it
NOISY_SPREAD = 1.5  # flag a measurement whose slowest repeat is this much slower than its fastest
LONG_CALL_REPEATS = ((0.5, 2), (0.1, 3))  # calls over 0.5 s get at most 2 repeats, over 0.1 s at most 3


# ---------------------------------------------------------------------------------------------
# timing
# ---------------------------------------------------------------------------------------------
@dataclass
class Timing:
    """The samples of one :func:`time_call` (seconds per call, one per repeat)."""

    samples_s: list
    inner_loops: int
    repeats: int
    warmup_s: float
    clock: str = "perf_counter"

    @property
    def median_s(self) -> float:
        return statistics.median(self.samples_s)

    @property
    def spread(self) -> float:
        """Slowest / fastest sample (1 for a single sample)."""
        return max(self.samples_s) / min(self.samples_s) if min(self.samples_s) > 0 else math.inf

    @property
    def noisy(self) -> bool:
        return self.spread > NOISY_SPREAD

    def to_dict(self) -> dict:
        return {"median_s": self.median_s, "samples_s": list(self.samples_s), "inner_loops": self.inner_loops,
                "repeats": self.repeats, "spread": self.spread}


def _timer(device, cpu_time: bool = False) -> tuple[str, Callable[[Callable, int], float]]:
    """(clock name, run(fn, n) -> seconds for n calls)."""
    if device is not None and torch.device(device).type == "cuda":
        def run_cuda(fn, n):
            torch.cuda.synchronize()
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            for _ in range(n):
                fn()
            end.record()
            end.synchronize()
            return start.elapsed_time(end) / 1e3
        return "cuda_event", run_cuda

    clock = time.process_time if cpu_time else time.perf_counter

    def run_cpu(fn, n):
        start = clock()
        for _ in range(n):
            fn()
        return clock() - start
    return ("process_time" if cpu_time else "perf_counter"), run_cpu


def time_call(fn: Callable[[], object], *, repeats: int = 5, min_repeat_s: float = 0.05, warmup: int = 1,
              long_call_repeats=(), budget_s: Optional[float] = None, device=None, cpu_time: bool = False) -> Timing:
    """Time ``fn()`` by the policy in the module docstring; returns a :class:`Timing`. ``cpu_time``
    (CPU only): time.process_time, this process's CPU time, instead of the wall clock."""
    clock, run = _timer(device, cpu_time)
    warm_s = 0.0
    for _ in range(max(1, warmup)):
        warm_s = run(fn, 1)
    if budget_s is not None and warm_s > budget_s:
        return Timing([warm_s], 1, 1, warm_s, clock)
    for threshold, most in long_call_repeats:
        if warm_s > threshold:
            repeats = min(repeats, most)
            break
    inner = max(1, math.ceil(min_repeat_s / max(warm_s, 1e-9)))
    samples, total = [], 0.0
    for _ in range(max(1, repeats)):
        elapsed = run(fn, inner)
        samples.append(elapsed / inner)
        total += elapsed
        if budget_s is not None and total > budget_s:
            break
    return Timing(samples, inner, len(samples), warm_s, clock)


@contextlib.contextmanager
def using_threads(n: Optional[int]):
    """``torch.set_num_threads(n)`` inside the block (None: unchanged), restored after."""
    before = torch.get_num_threads()
    if n is not None:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


# ---------------------------------------------------------------------------------------------
# environment
# ---------------------------------------------------------------------------------------------
def field_of(text: str, key: str, default: str = "unknown") -> str:
    """Value of the first 'key : value' line of text."""
    return next((line.split(":", 1)[1].strip() for line in text.splitlines() if line.strip().startswith(key)),
                default)


def git_head() -> Optional[str]:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO_ROOT,
                             capture_output=True, text=True, timeout=10)
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def extension_build() -> Optional[str]:
    """Which build of the C++ extension is loaded (it may be rebuilt between runs)."""
    module = sys.modules.get("procrustes._C")
    path = Path(getattr(module, "__file__", "") or "")
    if not path.is_file():
        return None
    mtime = datetime.fromtimestamp(path.stat().st_mtime, tz=timezone.utc).isoformat(timespec="seconds")
    return f"{path.name}, modified {mtime}, sha256 {hashlib.sha256(path.read_bytes()).hexdigest()[:12]}"


def command_line(argv=None) -> str:
    """How this script was invoked, relative to the repository root."""
    argv = sys.argv if argv is None else argv
    return "python " + " ".join([os.path.relpath(argv[0], REPO_ROOT)] + list(argv[1:]))


class Run:
    """One benchmark run: what the environment record compares its end against."""

    def __init__(self, argv=None, *, warn_backend: bool = True):
        import procrustes

        self.command = command_line(argv)
        self.started = time.perf_counter()
        self.load_at_start = os.getloadavg()[0]
        self.build_at_start = extension_build()
        if warn_backend and procrustes.backend() != "cpp":
            print(f"warning: procrustes backend is {procrustes.backend()!r}, not the C++ extension", file=sys.stderr)

    @property
    def elapsed_s(self) -> float:
        return time.perf_counter() - self.started

    def environment(self, **extra) -> dict:
        """The record (see the module docstring); ``extra`` adds the script's own fields. Warns on
        stderr when the extension file changed on disk during the run."""
        import numpy as np

        import procrustes

        cpuinfo = Path("/proc/cpuinfo")
        env = {
            "command": self.command,
            "cpu": field_of(cpuinfo.read_text(), "model name") if cpuinfo.exists() else platform.processor(),
            "os_cpu_count": os.cpu_count(),
            "aten_parallel_backend": field_of(torch.__config__.parallel_info(), "ATen parallel backend"),
            "load_average_1min_at_start": self.load_at_start,
            "load_average_1min_at_end": os.getloadavg()[0],
            "platform": platform.platform(),
            "python": platform.python_version(),
            "torch": torch.__version__,
            "numpy": np.__version__,
            "procrustes": procrustes.__version__,
            "procrustes_backend": procrustes.backend(),
            "procrustes_extension": self.build_at_start,
            "procrustes_extension_rebuilt_during_run": extension_build() != self.build_at_start,
        }
        if torch.cuda.is_available():
            env["cuda_device"] = torch.cuda.get_device_name()
            env["cuda_version"] = torch.version.cuda
        env.update(extra)
        env["git_head"] = git_head()
        if env["procrustes_extension_rebuilt_during_run"]:
            print("warning: the extension file changed on disk during the run; the timings used the build loaded "
                  f"at start ({self.build_at_start}); subprocesses may have loaded the new one", file=sys.stderr)
        return env


def environment_lines(env: dict, *, heading: Optional[str] = "## Environment") -> list:
    """The record as markdown bullets (the command first, in backticks)."""
    lines = [heading, ""] if heading else []
    lines.append(f"- command: `{env['command']}`")
    return lines + [f"- {k}: {v}" for k, v in env.items() if k != "command"]


# ---------------------------------------------------------------------------------------------
# results
# ---------------------------------------------------------------------------------------------
def write_results(stem: str, *, markdown: Optional[str] = None, payload=None, json_path: Optional[Path] = None,
                  no_write: bool = False, figures: Optional[dict] = None, results_dir: Path = RESULTS_DIR,
                  log=print) -> list:
    """Writes ``<results_dir>/<stem>.md`` (markdown), ``.json`` (payload) and, for each
    ``figures`` entry ``{suffix: draw(path)}``, ``<stem>.<suffix>`` -- unless ``no_write``; and
    the JSON to ``json_path`` when given. Returns the paths written (and logs each)."""
    text = None if payload is None else json.dumps(payload, indent=2, default=str) + "\n"
    written = []
    if json_path is not None and text is not None:
        Path(json_path).write_text(text)
        written.append(Path(json_path))
    if not no_write:
        results_dir = Path(results_dir)
        results_dir.mkdir(parents=True, exist_ok=True)
        if markdown is not None:
            (results_dir / f"{stem}.md").write_text(markdown)
            written.append(results_dir / f"{stem}.md")
        if text is not None and (results_dir / f"{stem}.json").resolve() not in [p.resolve() for p in written]:
            (results_dir / f"{stem}.json").write_text(text)
            written.append(results_dir / f"{stem}.json")
        for suffix, draw in (figures or {}).items():
            draw(results_dir / f"{stem}.{suffix}")
            written.append(results_dir / f"{stem}.{suffix}")
    for path in written:
        try:
            shown = path.resolve().relative_to(REPO_ROOT)
        except ValueError:
            shown = path
        log(f"wrote {shown}")
    return written


def add_standard_arguments(parser: argparse.ArgumentParser, *, quick: Optional[str] = None,
                           repeats: Optional[str] = None, min_repeat_s: Optional[str] = None,
                           threads: Optional[int] = None, no_write: str = "do not write benchmarks/results/*",
                           memory_child: bool = False) -> argparse.ArgumentParser:
    """``--json PATH`` and ``--no-write`` always; ``--quick``, ``--repeats``, ``--min-repeat-s``
    (each given its help text), ``--threads`` (given its default) and the hidden
    ``--memory-child SPEC`` where asked for."""
    if quick is not None:
        parser.add_argument("--quick", action="store_true", help=quick)
    parser.add_argument("--json", type=Path, metavar="PATH", help="also write the results as JSON to PATH")
    parser.add_argument("--no-write", action="store_true", help=no_write)
    if threads is not None:
        parser.add_argument("--threads", type=int, default=threads, help=f"torch.set_num_threads (default {threads})")
    if repeats is not None:
        parser.add_argument("--repeats", type=int, help=repeats)
    if min_repeat_s is not None:
        parser.add_argument("--min-repeat-s", type=float, help=min_repeat_s)
    if memory_child:
        parser.add_argument("--memory-child", metavar="SPEC", help=argparse.SUPPRESS)
    return parser


# ---------------------------------------------------------------------------------------------
# memory: one fresh child process per measurement
# ---------------------------------------------------------------------------------------------
CHILD_ENV_EXTRA = {"MALLOC_MMAP_THRESHOLD_": "65536"}  # fixed threshold: no heap reuse of big tensors


def proc_status_bytes(key: str) -> int:
    """VmRSS (current) or VmHWM (peak since exec or the last reset) of this process, in bytes."""
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) * 1024 for line in f if line.startswith(key + ":"))


def reset_peak_rss() -> bool:
    """Reset VmHWM to the current RSS (Linux >= 4.0); False where not permitted."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def malloc_trim() -> bool:
    """Give free heap memory back to the system (glibc), so freed blocks cannot hide allocations."""
    try:
        return bool(ctypes.CDLL("libc.so.6").malloc_trim(0))
    except (OSError, AttributeError):
        return False


def ru_maxrss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # kB on Linux


def measure_peak(call: Callable[[], object]) -> tuple[dict, object]:
    """(record, call's result) of one ``call()``: peak RSS growth over the RSS just before it
    (``peak_growth_bytes``), the raw marks, whether the peak mark could be reset, and the time
    of the single call. Run it in a fresh process (:func:`run_memory_child`)."""
    gc.collect()
    malloc_trim()
    was_reset = reset_peak_rss()
    rss_before, peak_before, ru_before = proc_status_bytes("VmRSS"), proc_status_bytes("VmHWM"), ru_maxrss_bytes()
    start = time.perf_counter()
    result = call()
    elapsed = time.perf_counter() - start
    peak_after, ru_after = proc_status_bytes("VmHWM"), ru_maxrss_bytes()
    record = {"peak_growth_bytes": peak_after - rss_before, "rss_before_bytes": rss_before,
              "peak_before_bytes": peak_before, "peak_after_bytes": peak_after, "peak_was_reset": was_reset,
              "new_peak_during_call": peak_after > peak_before, "ru_maxrss_before_bytes": ru_before,
              "ru_maxrss_after_bytes": ru_after, "single_call_s": elapsed}
    return record, result


def run_memory_child(script, spec: dict, *, timeout: float = 300) -> dict:
    """Runs ``python script --memory-child JSON(spec)`` in a fresh process and returns ``spec``
    merged with the JSON object the child printed last, or ``spec`` plus ``error`` (the last
    line of its stderr) when it failed. One attempt: no retries."""
    env = {**os.environ, **CHILD_ENV_EXTRA}
    try:
        proc = subprocess.run([sys.executable, str(Path(script).resolve()), "--memory-child", json.dumps(spec)],
                              cwd=REPO_ROOT, capture_output=True, text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        return {**spec, "error": f"timed out after {timeout} s"}
    lines = proc.stdout.strip().splitlines()
    if proc.returncode == 0 and lines:
        try:
            return {**spec, **json.loads(lines[-1])}
        except json.JSONDecodeError:
            pass
    return {**spec, "error": (proc.stderr.strip().splitlines() or ["no output"])[-1]}


def print_child_record(record: dict) -> None:
    """The child's side of :func:`run_memory_child`: its one line of JSON on stdout."""
    print(json.dumps(record), flush=True)
