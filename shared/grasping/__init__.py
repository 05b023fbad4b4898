"""Grasp geometry shared by the distill and planner services.

Hand-point features on a distilled cloud (inverse-distance weighted neighbours) and the
normal-based grasp sampler live here once, because both services need them: distill to
score demos for retrieval and to record demos in simulation, the planner to initialise
and optimise grasps.
"""
