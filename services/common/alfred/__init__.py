"""The ALFRED data model: ontology, layouts, trajectories, and a loader that finds
`traj_data.json` at any depth (the released layout and opaque held-out names alike)."""

from .ids import class_of, format_id, pivot_of
from .layouts import FloorPlanLayout, load_layout
from .loader import AlfredFormatError, data_hash, find_trajectories, iter_trajectories, load_trajectory
from .ontology import Ontology, load_ontology
from .records import TASK_TYPES, Annotation, HighStep, LowAction, ObjectPose, PddlParams, Trajectory, TrajectoryScene

__all__ = [
    "TASK_TYPES",
    "AlfredFormatError",
    "Annotation",
    "FloorPlanLayout",
    "HighStep",
    "LowAction",
    "ObjectPose",
    "Ontology",
    "PddlParams",
    "TrajectoryScene",
    "Trajectory",
    "class_of",
    "data_hash",
    "find_trajectories",
    "format_id",
    "iter_trajectories",
    "load_layout",
    "load_ontology",
    "load_trajectory",
    "pivot_of",
]
