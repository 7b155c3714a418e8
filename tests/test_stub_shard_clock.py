"""sitl_stub.shards' pipelined lock-step, without processes: steps answered out of order by the
shards are consumed tick by tick, in order, each tick with every shard's state of that tick; an
answer that does not fit the step it answers ends the stub (WorkerError)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from sitl_stub.app import StubConfig
from sitl_stub.shard_worker import STATE_FIELDS
from sitl_stub.shards import ShardedStub, WorkerError, _Shard


class _Proc:
    pid = 4242


class _Conn:
    def __init__(self) -> None:
        self.sent: list[Any] = []

    def send(self, msg: Any) -> None:
        self.sent.append(msg)


def _stub() -> tuple[ShardedStub, list[tuple[int, float, np.ndarray]]]:
    st = ShardedStub(StubConfig(vehicles=4), 2)
    st.shards = [_Shard(0, 0, 2, proc=_Proc(), conn=_Conn()),  # type: ignore[arg-type]
                 _Shard(1, 2, 2, proc=_Proc(), conn=_Conn())]  # type: ignore[arg-type]
    st._started = True
    seen: list[tuple[int, float, np.ndarray]] = []
    st._hooks = lambda t_s, tick, state: seen.append((tick, t_s, state.copy()))  # type: ignore[method-assign]
    return st, seen


def _answer(shard: _Shard, first_tick: int, m: int) -> tuple[str, int, np.ndarray, float]:
    """States that encode (tick, vehicle index) so that the consumer's merge can be checked."""
    arr = np.zeros((m, shard.count, STATE_FIELDS))
    for j in range(m):
        for v in range(shard.count):
            arr[j, v, 0] = (first_tick + j) * 100 + shard.first + v
    return ("state", first_tick + m - 1, arr, 0.001 * m)


def test_answers_out_of_order_are_consumed_in_tick_order_with_every_shards_state() -> None:
    st, seen = _stub()
    a, b = st.shards
    st._send_step(3)
    st._send_step(2)
    assert st.issued_tick == 5 and [m[1] for m in a.conn.sent] == [3, 2]  # type: ignore[attr-defined]
    st._on_state(b, _answer(b, 1, 3))
    assert seen == []  # shard a has not answered tick 1 yet
    st._on_state(b, _answer(b, 4, 2))
    st._on_state(a, _answer(a, 1, 3))
    assert [s[0] for s in seen] == [1, 2, 3]
    st._on_state(a, _answer(a, 4, 2))
    assert [s[0] for s in seen] == [1, 2, 3, 4, 5] and st.tick == 5
    for tick, t_s, state in seen:
        assert state[:, 0].tolist() == [tick * 100 + v for v in range(4)]
        assert t_s == pytest.approx(tick * st.dt_s)
    assert st._failure is None and a.per_tick_s > 0


def test_an_answer_that_does_not_fit_its_step_ends_the_stub() -> None:
    st, seen = _stub()
    a = st.shards[0]
    st._send_step(2)
    st._on_state(a, _answer(a, 1, 3))  # three ticks for a two-tick step
    assert isinstance(st._failure, WorkerError) and "worker 0" in str(st._failure)
    st2, _ = _stub()
    st2._on_state(st2.shards[0], _answer(st2.shards[0], 1, 1))  # nothing was asked
    assert isinstance(st2._failure, WorkerError) and "unasked" in str(st2._failure)
    assert seen == []
