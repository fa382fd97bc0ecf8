"""Stopping training cleanly: SIGINT (Ctrl-C) and SIGTERM (kill, a batch system's time limit)
only set a flag; the loop finishes its step, writes a checkpoint and raises Interrupted, so
the run resumes with ``--resume``. A second signal stops at once (KeyboardInterrupt)."""
from __future__ import annotations

import signal
import threading

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopSignals:
    def __init__(self):
        self.received = None
        self._previous = {}

    def _handler(self, signum, frame):
        if self.received is not None:  # the second one: the user means it
            raise KeyboardInterrupt
        self.received = signal.Signals(signum).name

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():  # handlers only install there
            for sig in SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc):
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)
        return False
