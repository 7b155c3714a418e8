"""Run a client library with native code (MAVSDK) in a process of its own, bounded in time.

MAVSDK 4.x runs its C++ core inside the Python process. It aborts the whole process when one of its
objects outlives the ``Mavsdk`` instance (a traceback that keeps a ``System`` alive is enough), and
its threads can keep the interpreter from exiting. Inside the test process that turns one failed
MAVSDK test into a SIGABRT of the whole pytest run. So each MAVSDK client runs in a spawned child:
the child returns its result (or the text of its exception) through a pipe and leaves with
``os._exit``; the parent waits a bounded time, kills the child if it is still there, and turns a
crash, a hang or an exception into an ordinary test failure that says which.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.connection
import os
import signal
import traceback
from collections.abc import Callable
from typing import Any


def _child(conn: multiprocessing.connection.Connection, fn: Callable[..., Any], args: tuple[Any, ...]) -> None:
    try:
        outcome: tuple[str, Any] = ("ok", fn(*args))
    except BaseException as err:  # the parent re-raises it as a failure; nothing else sees this process
        outcome = ("error", "".join(traceback.format_exception(err)))
    try:
        conn.send(outcome)
    finally:
        conn.close()
        os._exit(0)  # do not wait for the native library's threads


def run_isolated(fn: Callable[..., Any], *args: Any, timeout_s: float) -> Any:
    """``fn(*args)`` in a spawned process; its return value (picklable), or AssertionError saying what went wrong."""
    ctx = multiprocessing.get_context("spawn")
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(send, fn, args), name=f"isolated-{fn.__name__}", daemon=True)
    proc.start()
    send.close()
    outcome: tuple[str, Any] | None = None
    answered = False
    try:
        answered = recv.poll(timeout_s)
        if answered:
            try:
                outcome = recv.recv()
            except EOFError:
                outcome = None
    finally:
        recv.close()
        proc.join(5 if answered else 0)
        if proc.is_alive():
            proc.kill()
            proc.join(5)
    if outcome is None:
        code = proc.exitcode
        if not answered:
            how = f"gave no result within {timeout_s:g} s and was killed"
        elif code is not None and code < 0:
            how = f"died of {signal.Signals(-code).name}"
        else:
            how = f"exited with code {code} without a result"
        raise AssertionError(f"{fn.__name__}: the client process {how} (its stderr is in the captured output)")
    kind, payload = outcome
    if kind == "error":
        raise AssertionError(f"{fn.__name__} failed in its process:\n{payload}")
    return payload
