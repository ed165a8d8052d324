"""MuJoCo MJX: the rigid-body plant, the scene and the ray-cast laser."""
