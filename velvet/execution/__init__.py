"""Online stage in simulation: the pybullet world, objects, the simulated Velvet Fingers, grasp tests, the arm.

Modules (imported on use, so a missing optional dependency of one does not break the others):
    config        frozen settings (world, contacts, gripper, objects, grasp test)
    world         SimWorld: one pybullet client (never the default one), table, deterministic stepping
    objects       simulated objects from meshes (mass, inertia, convex decomposition)
    gripper_sim   SimulatedGripper: coupled closing actuator, spring-loaded distal joints, belts, pull-in
    grasp_test    grasp_outcome(): close at a stored grasp, lift, hold, shake -> GraspOutcome
    camera        WristCamera: eye-in-hand RGB-D (velvet.render + the synthetic Xtion sensor model)
    arm / kinematics / motion   the KUKA arm, IK and motion planning (arm engineer)
"""
