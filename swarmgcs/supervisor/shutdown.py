"""The way down: signals (the first Ctrl-C / SIGTERM / SIGHUP lands every vehicle, a second Ctrl-C
exits at once), the simulator child's death (every vehicle lost, exit status 3), and the landing
of every vehicle still in the air before the simulator is stopped."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal
import time
from collections.abc import AsyncIterator
from typing import TYPE_CHECKING

from swarmgcs.console import say
from swarmgcs.mavlink import CommandError, CommandPolicy, LinkClosed, WaitTimeout
from swarmgcs.mission import END_TIMEOUT_S, TERMINAL, Phase, VehicleMission
from swarmgcs.sitlproc import SitlProcess, exit_text
from swarmgcs.supervisor.core import SupervisorCore

if TYPE_CHECKING:
    from swarmgcs.supervisor.fleet import Supervisor

log = logging.getLogger("swarmgcs.supervisor")


class Shutdown(SupervisorCore):
    """The simulator watch and the landing before its stop (the module docstring)."""

    async def watch_simulator(self, sitl: SitlProcess) -> None:
        """The simulator child must live as long as the flight: its death is named, every mission
        ends LOST at once (nothing is left to command), exit status 3."""
        code = await sitl.wait_exit()
        t = self.sim_now()
        how = exit_text(code)
        self.sim_exit = {"returncode": code, "how": how, "t_s": round(t, 1)}
        self.ctx.links_gone = f"simulator exited ({how})"
        self.ctx.stop.set()
        self.ctx.capture_over.set()
        say(f"swarmgcs: simulator exited ({how}) at t = {t:.1f} s: vehicles lost")
        self._event("simulator_exited", -1, {"how": how, "returncode": code})

    async def land_before_stopping_simulator(self) -> None:
        """Never stop the simulator child under a flying vehicle: every vehicle still armed on a live
        link is landed (bounded), then every vehicle the simulator's truth shows in the air is waited
        for (bounded; a vehicle out of reach is landed by PX4's own failsafe). The operator is told why.
        Never raises."""
        try:
            await self._land_before_stop()
        except Exception:
            log.exception("landing before the simulator stops")

    async def _land_before_stop(self) -> None:
        if self.sitl is None or self.sim_exit is not None:
            return
        wall_timeout = self.ctx.link_timeout_wall_s()
        flying = [v for v in self.vehicles
                  if v.link is not None and v.link.state.link_ok(wall_timeout) and v.link.state.armed]
        if flying:
            names = ", ".join(v.name for v in flying)
            say(f"swarmgcs: {names} still in the air: landing before stopping the simulator")
            self._event("land_before_stop", -1, {"vehicles": [v.index for v in flying]})

            async def land(v: VehicleMission) -> None:
                assert v.link is not None
                try:
                    await v.link.land(policy=CommandPolicy(timeout_s=0.5, retries=3))
                    await v.link.wait_for(lambda s: not s.armed, END_TIMEOUT_S, what="disarmed before the stop")
                except (CommandError, WaitTimeout, LinkClosed) as err:
                    log.error("%s: not landed before the simulator stops: %s", v.name, err)

            try:
                async with asyncio.timeout(END_TIMEOUT_S + 5.0), asyncio.TaskGroup() as tg:
                    for v in flying:
                        tg.create_task(land(v), name=f"{v.name}.land")
            except TimeoutError:
                log.error("landing before the simulator stops: timed out")
        truth = self.truth
        if truth is None:
            return

        def in_air() -> list[VehicleMission]:
            out = []
            for v in self.vehicles:
                box = truth.vehicles[v.index] if v.index < len(truth.vehicles) else None
                tv = box.value if box is not None else None
                if tv is not None and box is not None and box.age_s() < 2.0 and (tv.armed or not tv.on_ground):
                    out.append(v)
            return out

        up = in_air()
        if not up:
            return
        say(f"swarmgcs: {', '.join(v.name for v in up)} still in the air (simulator truth): "
            "waiting for the landing before stopping the simulator")
        self._event("wait_landing_before_stop", -1, {"vehicles": [v.index for v in up]})
        deadline = time.monotonic() + END_TIMEOUT_S
        while up and time.monotonic() < deadline:
            await asyncio.sleep(0.25)  # polling the truth cache (Zenoh callbacks fill it), bounded
            up = in_air()
        if up:
            say(f"swarmgcs: {', '.join(v.name for v in up)} still in the air after {END_TIMEOUT_S:.0f} s: "
                "stopping the simulator anyway")


@contextlib.asynccontextmanager
async def _signals(sup: Supervisor) -> AsyncIterator[None]:
    loop = asyncio.get_running_loop()
    count = {"n": 0}

    def on_signal(signame: str) -> None:
        # Stop first, talk after: the console may be gone (SIGHUP: the terminal or SSH session
        # closed), and nothing said to it may keep the vehicles from landing.
        count["n"] += 1
        now = time.monotonic()
        if count["n"] == 1:
            sup.signal_t = now
            sup.ctx.land_all = True
            sup.ctx.stop.set()
            sup.ctx.capture_over.set()
            sup._event("shutdown", -1, {"signal": signame})
            say(f"\nswarmgcs: {signame}: landing every vehicle (again to exit at once)")
        elif signame == "SIGINT" and _exit_at_once(sup, now):  # a second Ctrl-C: the operator wants out now
            say("swarmgcs: exiting now")
            os._exit(130)
        elif signame == "SIGINT":  # the same keypress twice, or `timeout -s INT` (one intent)
            count["n"] = 1
            log.warning("SIGINT %.2f s after the first, before the landing started: counted as one",
                        now - (sup.signal_t or now))
        else:  # a repeated SIGTERM / SIGHUP: the landing goes on (it is bounded)
            log.warning("%s while landing: ignored (a second Ctrl-C exits at once)", signame)

    installed = []
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        try:
            loop.add_signal_handler(sig, on_signal, sig.name)
            installed.append(sig)
        except (NotImplementedError, RuntimeError):  # pragma: no cover - non-main thread
            pass
    try:
        yield
    finally:
        for sig in installed:
            loop.remove_signal_handler(sig)


def _exit_at_once(sup: Supervisor, now: float) -> bool:
    """A second Ctrl-C exits at once only when it is a second press: at least 1 s after the first
    (``timeout -s INT`` and a bouncing key send two within milliseconds) and after the landing started."""
    if sup.signal_t is None or now - sup.signal_t < 1.0:
        return False
    return any(v.phase is Phase.END or v.phase in TERMINAL for v in sup.vehicles) or not sup.vehicles
