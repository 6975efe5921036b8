# Default parameters of the lane_change_sim nodes that run_scenario.sh does not set itself (it passes
# this file to every node; set PARAMS_FILE to use another).  The script's options (dt, decision_dt,
# seed, mode, ...) are given with -p and are therefore not repeated here.
/sim_clock:
  ros__parameters:
    answer_timeout_s: 3.0
    startup_timeout_s: 60.0
/scenario_supervisor:
  ros__parameters:
    lane_width: 3.5
/lkv/sdp_driver:
  ros__parameters:
    lookup: linear
/lcv/sdp_driver:
  ros__parameters:
    lookup: linear
