"""Holding interrupts while something must not be cut in half (an episode's files being completed, a C
extension being imported: Ctrl-C inside `import mujoco` turns into an ImportError with a traceback)."""

from __future__ import annotations

import signal
import threading
from typing import Any


class signals_deferred:
    """`with signals_deferred(): ...` holds SIGINT (and SIGTERM/SIGHUP where the CLI routes them to an
    exception) while the block runs; a signal that came meanwhile is raised when it ends, through the
    handler it would have met (a KeyboardInterrupt)."""

    SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n))

    def __enter__(self) -> signals_deferred:
        self.pending: int | None = None
        self.saved: dict[int, Any] = {}
        if threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                if signal.getsignal(s) in (signal.SIG_IGN, signal.SIG_DFL, None):
                    continue  # not turned into an exception: nothing to defer
                self.saved[s] = signal.signal(s, self._hold)
        return self

    def _hold(self, signum: int, frame: Any) -> None:
        self.pending = self.pending or signum

    def __exit__(self, *exc: object) -> None:
        for s, handler in self.saved.items():
            signal.signal(s, handler)
        if self.pending is not None:
            handler = self.saved.get(self.pending)
            if callable(handler):
                handler(self.pending, None)  # raises as the signal would have
            raise KeyboardInterrupt
