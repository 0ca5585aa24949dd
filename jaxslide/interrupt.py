"""Ctrl-C for the ``jaxslide`` program: one line, an exit within a moment, no traceback.

:func:`exit_on_interrupt` must run before NumPy, JAX or tqdm start any thread (so
:mod:`jaxslide.__main__` calls it before importing the rest): it blocks SIGINT in the main
thread, which every thread started later inherits, and a waiting thread takes the signal.
Why not a Python signal handler: Python runs those only between bytecodes of the main thread,
so one waits for a running XLA compilation to return (seconds), and a KeyboardInterrupt raised
inside a JAX callback can end in a crash. The waiting thread exits with :data:`INTERRUPTED`
at once. Checkpoints are written to a temporary file and renamed, so the last complete one is
what stays.
"""

from __future__ import annotations

import os
import signal
import threading
from pathlib import Path

#: Exit status after Ctrl-C (128 + SIGINT, the shell's convention).
INTERRUPTED = 130
#: The running command's output folder ("out"), set once its arguments are parsed: the
#: message names it and its checkpoint.
OUTPUT: dict[str, str | None] = {"out": None}


def message() -> str:
    """The one line printed on Ctrl-C."""
    out = OUTPUT["out"]
    if not out:
        return "jaxslide: interrupted"
    checkpoint = Path(out) / "checkpoint.npz"
    if checkpoint.is_file():
        return (f"jaxslide: interrupted; the last checkpoint is kept in {checkpoint} "
                f"(continue with --resume)")
    return f"jaxslide: interrupted; what was written so far is in {out}"


def exit_on_interrupt() -> threading.Thread:
    """Block SIGINT in this thread and start the daemon thread that exits on it."""
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})

    def wait():
        signal.sigwait({signal.SIGINT})
        os.write(2, f"\n{message()}\n".encode())
        os._exit(INTERRUPTED)

    thread = threading.Thread(target=wait, name="jaxslide-interrupt", daemon=True)
    thread.start()
    return thread
