"""Grasp planning for the Velvet Fingers: planning model + preset contacts, Eq. 1 energy, simulated
annealing, Algorithm 1, grasp ranking.

Modules:
    gripper    VelvetFingersModel (VF2-derived dimensions, each a documented field), forward kinematics,
               preset contact sets of Fig. 2, collision boxes and their surface samples, urdf_text
               (the simulation's URDF from the same model: prismatic belt link per phalanx).
    objects    mesh repair (trimesh) or refusal, the planner's simplified working copy of a large
               mesh (> 20k faces), open3d RaycastingScene closest points, occupancy by the
               generalised winding number (winding),
               a signed-distance grid (exact values up to 3 cm out) for fast legality tests and
               the annealing's closest points (p - sdf grad/|grad|).
    energy     Eq. 1, vectorised over contacts and states; s = 3 mm (why: energy.py's docstring and
               tests/grasping/test_energy.py); the velvet energy (the planner's default): Eq. 1
               recalibrated plus a friction-cone term across opposing contacts (VelvetEnergyConfig).
    winding    generalised winding number (inside/outside, robust where one ray's parity is not).
    annealing  generic batched simulated annealing with GraspIt's Ingber schedule and neighbours;
               anneal_stream keeps a fixed number of chain slots busy and prunes hopeless chains.
    planner    Algorithm 1 (PlannerConfig = Table I), Grasp, PlanningResult, plan_grasps.
    ranking    the composite execution score (pure function).
    visualize  rerun logging of grasps (Fig. 3) and energy traces.

Legality is decided twice: during annealing against the distance grid at box-surface samples
(5 mm on the fingers, 1 cm on the palm, 3 cm groups and 1 cm sub-groups far from the object
skipped), and for every returned grasp by an exact check (object vertices inside the boxes, object
edges through them, box edges through the surface, box-surface samples inside the mesh by its
winding number, box corners below the table), both with a 2 mm penetration tolerance. The energy likewise:
the grid's during annealing, open3d's exact value for every returned grasp (kept only if <= E_max).
"""

from .annealing import AnnealingConfig, AnnealingResult, anneal
from .energy import DEFAULT_DISTANCE_SCALE_M, ENERGIES, VelvetEnergyConfig, contact_energy, velvet_energy
from .gripper import VelvetFingersModel, contact_set, link_frames, urdf_text
from .objects import ObjectGeometry, ObjectGeometryConfig, prepare_object
from .planner import FLAVOURS, MODES, Grasp, PlannerConfig, PlanningResult, plan_grasps
from .ranking import rank_grasps, ranking_scores

__all__ = [
    "AnnealingConfig", "AnnealingResult", "anneal", "DEFAULT_DISTANCE_SCALE_M", "ENERGIES", "VelvetEnergyConfig",
    "contact_energy", "velvet_energy",
    "VelvetFingersModel", "contact_set", "link_frames", "urdf_text", "ObjectGeometry", "ObjectGeometryConfig",
    "prepare_object", "FLAVOURS", "MODES", "Grasp", "PlannerConfig", "PlanningResult", "plan_grasps",
    "rank_grasps", "ranking_scores",
]
