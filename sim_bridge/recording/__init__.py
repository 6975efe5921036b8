"""Recording runs: rosbag2 MCAP bags, their repair, and Rerun recordings of runs."""
