# Default parameters of the lane_change_sim nodes (run_scenario.sh passes this file to every node;
# its own options override it).  Keys: /** applies to all nodes, /<ns>/<node> to one.
/**:
  ros__parameters:
    dt: 0.05            # s, simulation step
    decision_dt: 0.1    # s, decision period of every driver
/sim_clock:
  ros__parameters:
    mode: lockstep
    answer_timeout_s: 3.0
    startup_timeout_s: 60.0
/scenario_supervisor:
  ros__parameters:
    t_max: 20.0
    lane_width: 3.5
/lkv/sdp_driver:
  ros__parameters:
    lookup: linear
/lcv/sdp_driver:
  ros__parameters:
    lookup: linear
