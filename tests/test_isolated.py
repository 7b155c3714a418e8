"""tests/isolated.py: a client that aborts, hangs or raises in its own process fails its test, not the run."""

from __future__ import annotations

import os
import threading

import pytest
from isolated import run_isolated


def _value(x: int) -> dict[str, int]:
    return {"twice": 2 * x}


def _abort() -> None:
    os.abort()  # what MAVSDK's C++ core does when a System outlives its Mavsdk instance


def _hang() -> None:
    threading.Event().wait()


def _raise() -> None:
    raise ValueError("no autopilot")


def test_the_value_comes_back() -> None:
    assert run_isolated(_value, 21, timeout_s=60) == {"twice": 42}


def test_an_abort_is_a_failure_that_names_the_signal() -> None:
    with pytest.raises(AssertionError, match="_abort: the client process died of SIGABRT"):
        run_isolated(_abort, timeout_s=60)


def test_a_hang_is_killed_at_the_bound() -> None:
    with pytest.raises(AssertionError, match="_hang: the client process gave no result within 3 s and was killed"):
        run_isolated(_hang, timeout_s=3)


def test_an_exception_comes_back_with_its_traceback() -> None:
    with pytest.raises(AssertionError, match=r"(?s)_raise failed in its process:.*ValueError: no autopilot"):
        run_isolated(_raise, timeout_s=60)
