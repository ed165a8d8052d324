"""The robot: UR10 kinematics and the plants that integrate the applied input."""
