"""The reach-and-grasp controller: task variables and the batched least-squares step."""

from torch_gpis.control.controller import (
    OBJECT_POINTS,
    TABLE_POINTS,
    ControllerConfig,
    ReachGraspController,
    StepResult,
    default_tasks,
)
from torch_gpis.control.tasks import (
    Field,
    FingerOpposition,
    HandPosture,
    JointLimits,
    ObjectCollision,
    PalmAxis,
    PalmPosition,
    StepContext,
    TableCollision,
    TaskEval,
    TaskVariable,
    TipAlignment,
    TipPotential,
    TipSite,
)

__all__ = [
    "OBJECT_POINTS",
    "TABLE_POINTS",
    "ControllerConfig",
    "Field",
    "FingerOpposition",
    "HandPosture",
    "JointLimits",
    "ObjectCollision",
    "PalmAxis",
    "PalmPosition",
    "ReachGraspController",
    "StepContext",
    "StepResult",
    "TableCollision",
    "TaskEval",
    "TaskVariable",
    "TipAlignment",
    "TipPotential",
    "TipSite",
    "default_tasks",
]
