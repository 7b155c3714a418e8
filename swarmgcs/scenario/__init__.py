"""What the simulator and the ground station both need to agree on, and nothing else.

- ``airframe``: the airframe model (``config/airframes/<name>.toml``: mass, inertia, rotors,
  low-level gains), loaded strictly;
- ``dynamics``, ``control``, ``fleet``: the quadrotor plant, the rigid body of paper eq. 8-14 and
  the PX4-like cascade of eq. 15-21, vectorised over N vehicles;
- ``targets``: the target trajectories of a mission (``target_state``).

``sitl_stub`` flies its vehicles and its target through these modules; the ground station flies
the same plant offline (``swarmgcs.quadsim``, ``swarmgcs sim`` with ``[sim] model = "quadrotor"``)
and evaluates the mission's target path through ``targets``. This package imports nothing of the
ground station's control, MAVLink or I/O code and nothing of ``sitl_stub``; ``sitl_stub`` may
import it (docs/architecture.md §4).
"""
