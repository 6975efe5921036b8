"""The simulation core: one implementation of every model, shared by the batch and the ROS paths."""
