"""ROS-free simulation core of the two-vehicle lane change and its adapters (ROS nodes, MCAP, Rerun).

``sim_bridge.core`` holds the road, vehicle models, decision-makers, metrics and the scenario loop;
``sim_bridge.evaluation`` runs it in batch (the paper's Section IV).  The ROS nodes call the same code.
"""
