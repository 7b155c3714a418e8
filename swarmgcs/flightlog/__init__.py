"""Crash-safe flight log: an MCAP file of JSON messages with JSON-schema channels (Foxglove-ready).

Every run writes ``runs/<time>-<mission>/flight.mcap``. Each topic is one MCAP channel
(``message_encoding = "json"``) with a JSON Schema (``schema encoding = "jsonschema"``) registered
on the topic's first record, so Foxglove Studio plots and inspects every field.

Record schemas (what the ground station writes; every position/velocity is in the mission ENU
frame, metres, m/s; ``t_s`` is the run clock in seconds — sim time in simulated runs, Unix time in
live runs; it is stored as the MCAP ``log_time``, the wall clock of the ``write`` call as
``publish_time``). Fields marked * are required; extra fields are allowed everywhere.

``/run/meta`` — once, first, at the start of the run::

    {"mission"*: str, "P"*: [[float]] (dim×dim), "c"*: float, "alpha"*: float, "dim"*: 2|3,
     "vehicles"*: [int], "beta": float, "gamma": float, "control_rate_hz": float,
     "setpoint_mode": str, "target_kind": str, "start_unix_s": float}

``/vehicle/<id>/telemetry`` — each control tick (what the ground station believes)::

    {"pos_enu_m"*: [x, y, z], "vel_enu_m_s"*: [vx, vy, vz], "s": float|null (zᵀPz on the
     estimated target), "mode": str, "armed": bool, "mission_state": str, "link_age_s": float,
     "battery": float|null (remaining fraction 0..1)}

``/vehicle/<id>/setpoint`` — each setpoint sent::

    {"vel_enu_m_s"*: [3], "acc_enu_m_s2": [3], "pos_enu_m": [3]|null, "setpoint_mode": str,
     "limited": bool}

``/vehicle/<id>/monitor`` — live invariants::

    {"s"*: float, "dist_target_m": float, "min_separation_m": float, "distancing_ok": bool,
     "containment_ok": bool}

``/vehicle/<id>/estimate`` — the vehicle's target estimate::

    {"target_pos_enu_m"*: [3], "target_vel_enu_m_s": [3], "target_acc_enu_m_s2": [3]}

``/vehicle/<id>/truth`` and ``/target/truth`` — simulator ground truth, when there is one::

    {"pos_enu_m"*: [3], "vel_enu_m_s": [3]}

``/events`` — violations, failsafes, mode changes, operator commands::

    {"kind"*: str, "vehicle": int|null, "text": str, ...}

``/sensing/<id>/target``, ``/sensing/<id>/neighbors``, any other topic: a JSON object
(a permissive schema is registered).

Crash safety: a writer thread closes the current MCAP chunk and flushes it to the OS every
``flush_interval_s`` (0.25 s), so a process killed with SIGKILL loses at most the last
``flush_interval_s`` + one drain period (~0.3 s) of records; the summary section (indexes,
statistics) exists only after a clean :meth:`FlightLog.close`. The reader streams records from the
start and never needs the summary: it stops cleanly at a torn tail.

Cost on the caller: :meth:`FlightLog.write` encodes the dict to JSON (msgspec, a snapshot — the
caller may reuse the dict), frames the complete MCAP message record and appends that one ``bytes``
to a bounded deque (~1–2 µs per telemetry record; no object the garbage collector tracks stays
queued). The writer thread never holds the GIL for long: per batch of up to 512 records it only
reads each record's channel id and time (for the message indexes), then joins the batch and
compresses it into the open chunk's zstd frame; zstd, ``crc32`` and ``write()`` release the GIL.
(The ``mcap`` package's ``Writer.add_message`` costs several µs of pure Python per record; on the
writer thread that meant ~0.1 s/s of GIL-holding Python at 100 vehicles, and the event loop waited
up to the 5 ms switch interval for the GIL after every wake-up: 15 ms p99 tick jitter.)
The summary (schemas, channels, statistics, chunk indexes) is written with ``mcap.records``.
"""

from swarmgcs.flightlog.reader import FlightLogReader, RawMessage, read_flightlog
from swarmgcs.flightlog.schemas import schema_for_topic
from swarmgcs.flightlog.summary import jsonable, write_summary_json
from swarmgcs.flightlog.writer import FlightLog, FlightLogStats

__all__ = [
    "FlightLog",
    "FlightLogReader",
    "FlightLogStats",
    "RawMessage",
    "jsonable",
    "read_flightlog",
    "schema_for_topic",
    "write_summary_json",
]
