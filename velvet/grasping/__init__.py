"""Grasp planning for the Velvet Fingers: planning model + preset contacts, Eq. 1 energy, simulated
annealing, Algorithm 1, grasp ranking."""

from .annealing import AnnealingConfig, AnnealingResult, anneal
from .energy import DEFAULT_DISTANCE_SCALE_M, contact_energy
from .gripper import VelvetFingersModel, contact_set, link_frames, urdf_text
from .objects import ObjectGeometry, ObjectGeometryConfig, prepare_object
from .planner import FLAVOURS, MODES, Grasp, PlannerConfig, PlanningResult, plan_grasps
from .ranking import rank_grasps, ranking_scores

__all__ = [
    "AnnealingConfig", "AnnealingResult", "anneal", "DEFAULT_DISTANCE_SCALE_M", "contact_energy",
    "VelvetFingersModel", "contact_set", "link_frames", "urdf_text", "ObjectGeometry", "ObjectGeometryConfig",
    "prepare_object", "FLAVOURS", "MODES", "Grasp", "PlannerConfig", "PlanningResult", "plan_grasps",
    "rank_grasps", "ranking_scores",
]
