"""The robot arm that runs a program: catalogue, kinematics, redundancy resolution."""
