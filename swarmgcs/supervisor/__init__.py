"""The fleet supervisor: vehicle missions, the capture loop, monitors, outputs, shutdown.

Structure (one asyncio.TaskGroup, every task named):

- ``uav<i>.mission`` per vehicle: its state machine (swarmgcs.mission), from link-up to landed;
- ``fleet.capture``: the capture law (eq. 4-5) for every vehicle in CAPTURE at the control rate,
  evaluated in one vectorised call, each vehicle's setpoint handed to its own setpoint stream.
  (Evaluating the law in one numpy call instead of N per-vehicle tasks costs one call's overhead
  per tick instead of N; the per-vehicle *missions* stay independent tasks, so a lost vehicle only
  drops out of the array.)
- ``fleet.monitor``: invariants on the ground station's own estimates and, when a simulator
  publishes it on Zenoh, on ground truth; the run is judged on truth when there is truth.
- ``fleet.ui``: the live terminal view (or plain progress lines when stdout is not a terminal).

Shutdown: the first Ctrl-C / SIGTERM sets ``stop`` with "land": every mission lands its vehicle
and waits for disarm (bounded, shielded). A second Ctrl-C exits at once.

The parts (one module each):

- ``options``: :class:`RunOptions`; ``clock``: the mission clock (sim time, speed factor);
- ``core``: the shared state, the event fan-out, containment, the target;
- ``takeoff``: the fleet's take-off gate; ``control``: the control loop (``fleet.capture``);
- ``judge``: the monitors and the capture phase (``fleet.monitor``); ``recorder``: the samples it records;
- ``verdict``: summary.json's figures; ``operator_ui``: operator commands and the terminal view;
- ``shutdown``: signals, the simulator's death, the landing before it stops;
- ``fleet``: :class:`Supervisor`, the parts assembled; ``runner``: :func:`run_mission`, the wiring.
"""

from swarmgcs.supervisor.core import _wait_event as _wait_event
from swarmgcs.supervisor.fleet import Supervisor
from swarmgcs.supervisor.options import RunOptions
from swarmgcs.supervisor.runner import run_mission
from swarmgcs.supervisor.shutdown import _exit_at_once as _exit_at_once

__all__ = ["RunOptions", "Supervisor", "run_mission"]
