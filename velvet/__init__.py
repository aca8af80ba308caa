"""velvet: RGB-D object scanning, recognition and grasping for the Velvet Fingers gripper.

Stages live in subpackages (acquisition, tsdf, recognition, grasping, execution, datasets); the
shared core is geometry (SE(3) on 4x4 arrays), camera (pinhole model, RGB-D frames), db (the model
and grasp database), viz (rerun logging) and cli (the ``velvet`` command).
"""

__version__ = "0.1.0"
