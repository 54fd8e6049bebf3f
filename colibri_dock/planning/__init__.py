"""Planning: from trocar estimates to robot commands (pure computation, no I/O).

``planner`` (:class:`StagedPlanner`, one handler per stage), ``types`` (``Stage``, ``Command``,
``PlanStep``), ``intake`` (the estimates placed in the base frame), ``fusion`` (the TEP's 3D
point from rays and hub depths), ``tip_correction`` (the hand-eye from the seen tip), ``gate``
(the pre-insertion gate), ``gate_flow`` (the gate in the planner's cycle, the retreat),
``limits`` (the motion envelope and the joint range). Every command goes out through the safety
layer (:mod:`colibri_dock.safety`), never from here.
"""

from colibri_dock.planning.limits import PlannerLimits
from colibri_dock.planning.planner import StagedPlanner
from colibri_dock.planning.types import MOTION_STAGES, Command, PlanStep, Stage, adaptive_gain

__all__ = ["MOTION_STAGES", "Command", "PlanStep", "PlannerLimits", "Stage", "StagedPlanner", "adaptive_gain"]
