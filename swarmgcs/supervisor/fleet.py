"""The :class:`Supervisor`: the parts of this package assembled into one object
(``swarmgcs/supervisor/__init__.py`` names what each part owns)."""

from __future__ import annotations

from swarmgcs.supervisor.control import ControlLoop
from swarmgcs.supervisor.judge import Judge
from swarmgcs.supervisor.operator_ui import OperatorUI
from swarmgcs.supervisor.shutdown import Shutdown
from swarmgcs.supervisor.takeoff import TakeoffGate
from swarmgcs.supervisor.verdict import Verdict


class Supervisor(Judge, Verdict, ControlLoop, OperatorUI, Shutdown, TakeoffGate):
    """One run's fleet supervisor: its state is :class:`~swarmgcs.supervisor.core.SupervisorCore`'s,
    each base adds one concern (its tasks are started by ``swarmgcs/supervisor/runner.py``)."""
