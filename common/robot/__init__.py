"""The one Panda model of the project and the robotics every service shares.

    panda.xml      MJCF of the arm and Franka Hand (MuJoCo for the sim, pinocchio for the rest)
    limits         joint and Cartesian limits (Panda; FR3 alongside)
    kinematics     forward kinematics and Jacobians, single (pinocchio) and batched (numpy)
    gripper        the hand's frames, geometry and grasp-pose conventions (GraspNet conversion)
    ik             batched damped-least-squares IK; a Trac-IK-like single-target solver
    collision      the robot as spheres: clearance from clouds, tables and itself
    paths          straight-line checks, RRT-Connect (batched checks), Cartesian lines

Nothing here imports from services/ or talks to the bus.
"""
