"""The operator's side: commands from MQTT and the live page (hold, resume, land; one ack each,
one at a time) and the terminal view (a live table, or progress lines when stdout is not a terminal)."""

from __future__ import annotations

import asyncio
import logging
import math
from typing import Any

import numpy as np

from swarmgcs.capture import ellipsoidal_distance
from swarmgcs.console import say
from swarmgcs.mavlink import CommandError, LinkClosed, WaitTimeout
from swarmgcs.supervisor.core import SupervisorCore, _wait_event
from swarmgcs.telemetry import OperatorCommand, Telemetry

log = logging.getLogger("swarmgcs.supervisor")


class OperatorUI(SupervisorCore):
    """The ``fleet.operator`` and ``fleet.ui`` tasks (the module docstring)."""

    async def operator_loop(self, tm: Telemetry) -> None:
        """Operator commands from MQTT (already authenticated and validated by Telemetry). Every
        command gets one ack, also one interrupted or still waiting when the fleet stops."""
        cmd: OperatorCommand | None = None
        try:
            while True:
                cmd = await tm.commands.get()
                ok, reason = await self.operator_command(cmd)
                tm.ack(cmd.id, ok, reason)
                cmd = None
        finally:
            if cmd is not None:
                tm.ack(cmd.id, False, "interrupted: the ground station stopped taking commands")
            tm.commands.drain("not executed: the ground station stopped taking commands")

    async def operator_command(self, cmd: OperatorCommand, source: str = "mqtt") -> tuple[bool, str]:
        """Apply one validated operator command (MQTT or the live page) and record its event."""
        async with self._operator_lock:
            ok, reason = await self._apply(cmd)
        detail = {"id": cmd.id, "action": cmd.action, "vehicles": list(cmd.vehicles), "ok": ok, "reason": reason}
        if source != "mqtt":
            detail["source"] = source
        self._event("operator", -1, detail)
        return ok, reason

    async def _apply(self, cmd: OperatorCommand) -> tuple[bool, str]:
        by_id = {v.index: v for v in self.vehicles}
        reasons: list[str] = []
        for vid in cmd.vehicles:
            v = by_id.get(vid)
            if v is None:
                reasons.append(f"unknown vehicle {vid}")
                continue
            try:
                async with asyncio.timeout(self.ctx.deadline(5.0) + 1.0):
                    if cmd.action == "hold":
                        r = await v.operator_hold()
                    elif cmd.action == "resume":
                        r = await v.operator_resume()
                    else:
                        r = v.operator_land()
            except (TimeoutError, CommandError, WaitTimeout, LinkClosed) as err:
                r = f"{v.name}: {type(err).__name__}: {err}"
            if r is not None:
                reasons.append(r)
        return (not reasons, "; ".join(reasons))

    # ------------------------------------------------------------------------------------ UI
    async def ui_loop(self, live: bool) -> None:
        if not live:
            last = ""
            while not await _wait_event(self.missions_done, 1.0):
                line = " ".join(f"{v.name}:{v.phase}" for v in self.vehicles)
                if line != last and not self.opts.json_out:
                    say(f"[{self.sim_now():7.1f} s] {line}")
                    last = line
            return
        from rich.live import Live

        try:
            with Live(self._table(), refresh_per_second=4, transient=False) as lv:
                while not await _wait_event(self.missions_done, 0.25):
                    lv.update(self._table())
                lv.update(self._table())
        except (OSError, ValueError) as exc:  # the terminal went away: the flight goes on without a view
            log.warning("live view stopped: %s", exc)
            while not await _wait_event(self.missions_done, 1.0):
                pass

    def _table(self) -> Any:
        from rich.table import Table

        t = Table(title=f"swarmgcs — {self.mission.name}  t = {self.sim_now():.1f} s", expand=False)
        for col in ("vehicle", "state", "mode", "armed", "link age s", "home E,N m", "s = zᵀPz", "dist to target m"):
            t.add_column(col)
        tgt = self.target_now()
        for v in self.vehicles:
            st = v.link.state if v.link is not None else None
            mode = st.heartbeat.mode_name if st is not None and st.heartbeat is not None else "-"
            armed = "yes" if st is not None and st.armed else "no"
            age = f"{st.heartbeat_age_s * self.speed:.1f}" if st is not None and st.heartbeat else "-"
            m = v.measured_enu(max_age_s=math.inf)
            s_txt, dist_txt = "-", "-"
            if m is not None and tgt is not None:
                z = m[0][: self.d] - tgt[0][: self.d]
                s_txt = f"{float(ellipsoidal_distance(z, self.params.P)):.3f}"
                dist_txt = f"{float(np.linalg.norm(m[0] - tgt[0])):.1f}"
            home = "-" if v.frame is None else f"{v.frame.t_enu_m[0]:.1f}, {v.frame.t_enu_m[1]:.1f}"
            t.add_row(v.name, str(v.phase), mode, armed, age, home, s_txt, dist_txt)
        judge = self.mon_truth if self.mon_truth.last_s else self.mon_est
        c2 = self.params.c**2
        inside = sum(1 for s in judge.last_s.values() if 1.0 < s <= c2)
        t.caption = (
            f"contained {inside}/{self.n}  (1 < s ≤ c² = {c2:.2f})   violations {judge.violations}   "
            f"settle {judge.settle_time_s if judge.settle_time_s is not None else '-'}"
        )
        return t
