"""rerun logging of planned grasps (Fig. 3): approach (y, red) and lateral (x, blue) arrows, the
gripper's boxes at its opening for the best grasps, energy traces on the ``iteration`` timeline."""

from __future__ import annotations

import numpy as np

from ..mesh import Mesh
from ..viz import Recorder
from .gripper import VelvetFingersModel, collision_boxes, link_frames

__all__ = ["log_planning_result", "ARROW_LENGTH_M", "BEST_GRASPS_SHOWN"]

#: Length of the approach / lateral arrows (a few centimetres reads well on tabletop objects).
ARROW_LENGTH_M = 0.03
#: Grasps drawn with the full gripper (the lowest-energy ones per flavour).
BEST_GRASPS_SHOWN = 5
GRIPPER_COLOURS = {"pinch": np.array([240, 170, 40], dtype=np.uint8),
                   "envelope": np.array([60, 190, 120], dtype=np.uint8)}


def log_planning_result(recorder: Recorder, mesh: Mesh, result, *, model: VelvetFingersModel,
                        best: int = BEST_GRASPS_SHOWN) -> None:
    """Log the object (its frame is the world here) with its mesh and grasps under
    ``world/objects/<name>`` (grasps in the object frame: they follow the object when a later stage
    gives it a pose) and the energy traces under ``plots/grasping``."""
    name = result.object_name
    path = recorder.log_object(name, mesh=mesh)
    for flavour in result.requested:
        grasps = [g for g in result.grasps if g.flavour == flavour]
        if grasps:
            # Arrows start at the grasp origin, as in Fig. 3.
            recorder.log_grasps(name, np.stack([g.T_object_gripper for g in grasps]), group=flavour,
                                length_m=ARROW_LENGTH_M, static=True)
            order = np.argsort([g.energy for g in grasps], kind="stable")[:best]
            for rank, i in enumerate(order):
                g = grasps[i]
                base = f"{path}/grasps/{flavour}/best/{rank}"
                recorder.transform(base, g.T_object_gripper, static=True)
                frames = link_frames(model, g.alpha_rad)
                for box in collision_boxes(model):
                    recorder.transform(f"{base}/{box.link}", frames[box.link], static=True)
                    recorder.boxes(f"{base}/{box.link}/box", np.array([box.center_link]),
                                   np.array([box.half_extents]), colors=GRIPPER_COLOURS[flavour], static=True)
                recorder.text(f"{base}/info", f"{flavour} grasp {rank}: E = {g.energy:.2f}, "
                                              f"alpha = {np.degrees(g.alpha_rad):.1f} deg")
        traces = result.traces.get(flavour)
        if traces is not None and len(traces):
            for step in range(traces.shape[1]):
                recorder.set_iteration(step)
                for j, trace in enumerate(traces):
                    recorder.scalar(f"plots/grasping/{name}/{flavour}/chain_{j}", float(trace[step]))
