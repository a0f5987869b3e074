"""Navigation on occupancy maps (SKILL-IL's second environment), batched in numpy.

Maps in the ROS map_server format (``maps``), quantised to a coarse grid (``grid``), seeded
procedural maps for training (``procedural``).
"""
