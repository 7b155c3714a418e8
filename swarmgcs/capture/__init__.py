"""Pure numpy capture law (paper eq. 4-7) and ellipsoid metrics (target trajectories: ``swarmgcs.scenario.targets``).

The law's pieces that make setpoints (``law.capture_control``, ``law.closing_speed_guard``) are
composed in one place only, ``swarmgcs.capture.controller``; they are not re-exported here.
"""

from swarmgcs.capture.ellipsoid import ContainmentMargin, balance_level, containment_margin, semi_axes_m
from swarmgcs.capture.law import (
    CaptureParams,
    barrier_term,
    ellipsoidal_distance,
    interaction_from_offsets,
    interaction_term,
)
from swarmgcs.capture.repulsion import RepulsionKind, repulsion_force, repulsion_magnitude

__all__ = [
    "CaptureParams",
    "ContainmentMargin",
    "RepulsionKind",
    "balance_level",
    "barrier_term",
    "containment_margin",
    "ellipsoidal_distance",
    "interaction_from_offsets",
    "interaction_term",
    "repulsion_force",
    "repulsion_magnitude",
    "semi_axes_m",
]
