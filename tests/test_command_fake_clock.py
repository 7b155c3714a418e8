"""The MAVLink command protocol on a virtual clock: deadlines, retries, confirmation, IN_PROGRESS.

``CommandSender`` is sans-IO (a ``send`` callback in, ``handle_ack`` for ACKs). The tests run it on
an event loop whose clock is virtual: when nothing is ready to run, the loop jumps straight to the
next timer, so the elapsed *virtual* time of a retry sequence is exact (and most of them take no
wall time).
The fake autopilot answers from timers on the same clock.
"""

from __future__ import annotations

import asyncio
import itertools
from collections.abc import Callable, Coroutine
from typing import Any, TypeVar

import pytest

from swarmgcs.mavlink import (
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_IN_PROGRESS,
    MAV_RESULT_TEMPORARILY_REJECTED,
    CommandDenied,
    CommandPolicy,
    CommandSender,
    CommandTemporarilyRejected,
    CommandTimeout,
    mavlink2,
)

T = TypeVar("T")
GCS_SYS, GCS_COMP = 245, 190
VEH_SYS, VEH_COMP = 1, 1
ARM = mavlink2.MAV_CMD_COMPONENT_ARM_DISARM


class VirtualClockLoop(asyncio.SelectorEventLoop):
    """An event loop whose time() only advances by jumping to the next scheduled timer."""

    def __init__(self) -> None:
        super().__init__()
        self._virtual_s = 0.0

    def time(self) -> float:
        return self._virtual_s

    def _run_once(self) -> None:
        ready = self._ready  # type: ignore[attr-defined]
        scheduled = self._scheduled  # type: ignore[attr-defined]
        if not ready and scheduled:
            when = scheduled[0].when()
            self._virtual_s = max(self._virtual_s, when)
        super()._run_once()  # type: ignore[misc]


def run_virtual(coro: Coroutine[Any, Any, T]) -> T:
    loop = VirtualClockLoop()
    try:
        return loop.run_until_complete(coro)
    finally:
        loop.close()


def _ack(command: int, result: int, *, progress: int = 0, target: tuple[int, int] = (GCS_SYS, GCS_COMP)) -> Any:
    """A COMMAND_ACK as it arrives from the vehicle (packed and parsed, so the header is real)."""
    tx = mavlink2.MAVLink(None, srcSystem=VEH_SYS, srcComponent=VEH_COMP)
    rx = mavlink2.MAVLink(None)
    buf = mavlink2.MAVLink_command_ack_message(command, result, progress, 0, *target).pack(tx)
    msgs = rx.parse_buffer(buf)
    assert msgs
    return msgs[0]


class FakeAutopilot:
    """Answers each COMMAND_LONG after ``latency_s`` with the next scripted reply (None = silence)."""

    def __init__(self, script: list[list[tuple[int, float]] | None], latency_s: float = 0.01) -> None:
        self.script = list(script)
        self.latency_s = latency_s
        self.received: list[tuple[float, int]] = []  # (virtual time, confirmation)
        self.sender: CommandSender | None = None

    def send(self, target: int, msg: Any) -> None:
        loop = asyncio.get_running_loop()
        self.received.append((loop.time(), int(msg.confirmation)))
        replies = self.script.pop(0) if self.script else None
        if replies is None:
            return
        for delay, (result, progress) in enumerate(replies):
            loop.call_later(self.latency_s * (delay + 1) + 0.0, self._deliver, int(msg.command), result, progress)

    def _deliver(self, command: int, result: int, progress: float) -> None:
        assert self.sender is not None
        self.sender.handle_ack(_ack(command, result, progress=int(progress)))


def _sender(ap: FakeAutopilot, policy: CommandPolicy | None = None) -> CommandSender:
    s = CommandSender(ap.send, system_id=GCS_SYS, component_id=GCS_COMP, policy=policy or CommandPolicy())
    ap.sender = s
    return s


def _run(ap: FakeAutopilot, policy: CommandPolicy | None = None) -> Callable[[], Coroutine[Any, Any, Any]]:
    sender = _sender(ap, policy)

    async def go() -> Any:
        return await sender.command_long(VEH_SYS, VEH_COMP, ARM, (1.0,))

    return go


def test_silence_retries_with_confirmation_then_times_out_after_four_deadlines() -> None:
    ap = FakeAutopilot([None, None, None, None])

    async def go() -> tuple[float, BaseException]:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        with pytest.raises(CommandTimeout) as info:
            await _run(ap, CommandPolicy(timeout_s=0.5, retries=3))()
        return loop.time() - t0, info.value

    elapsed, err = run_virtual(go())
    assert [c for _, c in ap.received] == [0, 1, 2, 3]  # confirmation bumped on each resend
    sent_at = [t for t, _ in ap.received]
    assert sent_at == pytest.approx([0.0, 0.5, 1.0, 1.5])  # one deadline per try
    assert elapsed == pytest.approx(2.0)
    assert getattr(err, "attempts", None) == 4


def test_accepted_on_the_third_try() -> None:
    ap = FakeAutopilot([None, None, [(MAV_RESULT_ACCEPTED, 0)]])
    ack = run_virtual(_run(ap)())
    assert ack.result == MAV_RESULT_ACCEPTED
    assert [c for _, c in ap.received] == [0, 1, 2]


def test_in_progress_extends_the_wait_beyond_the_try_deadline() -> None:
    # IN_PROGRESS at 0.01 s, then the final ACCEPTED 2.5 s later: longer than the 0.5 s try deadline
    ap = FakeAutopilot([[(MAV_RESULT_IN_PROGRESS, 10)]])

    async def go() -> tuple[float, Any]:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        loop.call_later(2.5, ap._deliver, ARM, MAV_RESULT_ACCEPTED, 0)
        ack = await _run(ap, CommandPolicy(timeout_s=0.5, retries=3, in_progress_timeout_s=3.0))()
        return loop.time() - t0, ack

    elapsed, ack = run_virtual(go())
    assert ack.result == MAV_RESULT_ACCEPTED
    assert len(ap.received) == 1  # no resend while IN_PROGRESS
    assert elapsed == pytest.approx(2.5)


def test_in_progress_then_silence_times_out_after_the_in_progress_window() -> None:
    ap = FakeAutopilot([[(MAV_RESULT_IN_PROGRESS, 10)]])

    async def go() -> float:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        with pytest.raises(CommandTimeout):
            await _run(ap, CommandPolicy(timeout_s=0.5, retries=3, in_progress_timeout_s=3.0))()
        return loop.time() - t0

    elapsed = run_virtual(go())
    assert 3.0 <= elapsed <= 3.0 + 0.5 * 4 + 0.1


@pytest.mark.parametrize(
    ("result", "error"),
    [(MAV_RESULT_DENIED, CommandDenied), (MAV_RESULT_TEMPORARILY_REJECTED, CommandTemporarilyRejected)],
    ids=["denied", "temporarily_rejected"],
)
def test_refusals_raise_typed_errors_without_retrying(result: int, error: type[Exception]) -> None:
    ap = FakeAutopilot([[(result, 0)]])

    async def go() -> None:
        with pytest.raises(error) as info:
            await _run(ap)()
        assert getattr(info.value, "result", None) == result

    run_virtual(go())
    assert len(ap.received) == 1


def test_duplicate_ack_is_ignored_and_does_not_answer_the_next_command() -> None:
    # PX4 ACKs DO_SET_MODE twice; the second copy of an ACCEPTED must not answer a later DENIED.
    ap = FakeAutopilot([[(MAV_RESULT_ACCEPTED, 0), (MAV_RESULT_ACCEPTED, 0)], [(MAV_RESULT_DENIED, 0)]])
    sender = _sender(ap)

    async def go() -> None:
        first = await sender.command_long(VEH_SYS, VEH_COMP, ARM, (1.0,))
        assert first.result == MAV_RESULT_ACCEPTED
        with pytest.raises(CommandDenied):
            await sender.command_long(VEH_SYS, VEH_COMP, ARM, (1.0,))

    run_virtual(go())
    assert sender.stats.acks_unmatched >= 1


# --------------------------------------------------------------------------------------------
# SetpointStream: the wire rate is the control rate, and gaps are filled at that rate
# --------------------------------------------------------------------------------------------
class _RecordingLink:
    """The two members of VehicleLink a SetpointStream uses."""

    name = "vehicle1"

    def __init__(self) -> None:
        self.sent: list[tuple[float, Any]] = []

    def send_setpoint(self, sp: Any) -> None:
        self.sent.append((asyncio.get_running_loop().time(), sp))


def test_setpoint_stream_does_not_add_fill_ins_between_punctual_updates() -> None:
    from swarmgcs.mavlink import LocalNedSetpoint, SetpointStream

    rate_hz, period = 50.0, 0.02
    sp = LocalNedSetpoint(vel_ned_m_s=(1.0, 0.0, 0.0), acc_ned_m_s2=(0.0, 0.0, 0.0))

    async def scenario() -> tuple[_RecordingLink, SetpointStream]:
        link = _RecordingLink()
        stream = SetpointStream(link, rate_hz=rate_hz, max_age_s=0.1)  # type: ignore[arg-type]
        async with stream:
            loop = asyncio.get_running_loop()
            t0 = loop.time() + 0.011  # the control loop's phase is not the stream's
            for k in range(100):  # 2 s of updates at the control rate, with ±3 ms jitter
                await asyncio.sleep(max(0.0, t0 + k * period + (0.003 if k % 2 else -0.003) - loop.time()))
                stream.update(sp)
            await asyncio.sleep(0.5)  # virtual time: the control loop stops for 0.5 s
        return link, stream

    link, stream = run_virtual(scenario())
    times = [t for t, _ in link.sent]
    live = [t for t in times if t <= 0.011 + 99 * period + 0.004]
    # one hold before the first update, then exactly one transmission per update
    assert len(live) == 1 + 100, f"{len(live)} setpoints on the wire for 100 updates"
    gaps = [b - a for a, b in itertools.pairwise(times)]
    assert max(gaps) <= 1.5 * period + 1e-9
    # after the last update: fill-ins at the rate (50 Hz) while fresh, then holds at the rate
    after = [(t, s) for t, s in link.sent if t > live[-1]]
    assert 24 <= len(after) <= 26, len(after)
    fresh = [s for t, s in after if t - live[-1] <= 0.1]
    assert fresh and all(s is sp for s in fresh)
    assert stream.holding and stream.hold_count == len(after) - len(fresh) + 1
