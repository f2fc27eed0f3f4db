"""SIGINT / SIGTERM during a command: remove the temporary output files, one line on stderr,
exit status 128 + signal (docs/output.md)."""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time

# After SIGINT / SIGTERM the main thread gets GRACE_S seconds to unwind (removing its temporary
# file, atomic_path) before the watcher thread does the same cleanup and exits. A Python handler
# runs only when the main thread is back in the interpreter; the XLA compiles tried here return
# at once (a SIGINT during jit(rollout)'s compile was handled within 0.2 s), the watcher is for C++
# code that does not.
GRACE_S = 1.0
_EXIT_LOCK = threading.Lock()


def finish(command: str, signum: int) -> None:
    """The interrupt exit: remove open temporary files, one line on stderr, ``os._exit(128 +
    signum)`` (130 SIGINT, 143 SIGTERM). ``os._exit``: no interpreter shutdown, which can crash
    in XLA after an interrupted compile. The first caller (main or watcher thread) wins."""
    from dem_jax.output import STATE

    _EXIT_LOCK.acquire()  # never released: whoever gets here second waits for the exit
    for tmp in list(STATE["temps"]):
        with contextlib.suppress(OSError):
            os.unlink(tmp)
    out = STATE["out"]
    if out is None:
        what = "no output written"
    elif out in STATE["written"]:
        what = f"{out} was written before the interrupt"
    else:
        what = f"no output written to {out}"
    name = signal.Signals(signum).name
    with contextlib.suppress(Exception):
        sys.stdout.flush()
    lead = "\n" if sys.stderr.isatty() else ""  # past a progress bar's line
    os.write(2, f"{lead}dem-jax {command}: interrupted ({name}), {what}\n".encode())
    os._exit(128 + signum)


@contextlib.contextmanager
def interrupts(command: str):
    """SIGINT / SIGTERM raise :class:`dem_jax.output.Interrupted` in the main thread and wake a
    watcher thread (``signal.set_wakeup_fd``: written by the C-level handler at once) that calls
    :func:`finish` if the main thread has not within :data:`GRACE_S`. Previous handlers are
    restored on exit (``main`` also runs inside the test process). No-op off the main thread."""
    from dem_jax.output import STATE, Interrupted

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        if STATE["signal"] is not None:
            return  # a second Ctrl-C while unwinding: already leaving
        STATE["signal"] = signum
        raise Interrupted(signum)

    rfd, wfd = os.pipe()
    os.set_blocking(wfd, False)

    def watch():
        # owns rfd: closing it here, not in main, keeps a reused fd number from being read
        with os.fdopen(rfd, "rb", buffering=0) as pipe:
            while data := pipe.read(1):  # b"": main() returned and closed the write end
                if data[0] in (signal.SIGINT, signal.SIGTERM):
                    time.sleep(GRACE_S)
                    finish(command, data[0])

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    old_fd = signal.set_wakeup_fd(wfd, warn_on_full_buffer=False)
    threading.Thread(target=watch, name="dem-jax-interrupt", daemon=True).start()
    try:
        yield
    finally:
        signal.set_wakeup_fd(old_fd)
        for s, h in old.items():
            signal.signal(s, h)
        os.close(wfd)  # the watcher reads EOF, closes its end and ends
