# The LCV MDP with the SDP weights calibrated to real drivers (policy-tools calibrate, 5 grouped
# folds of the 30 unique NGSIM interactions: safety x4, comfort 0.2;
# held-out replay position RMSE 3.01 m against 3.21 m for the
# hand-picked defaults).  Not the default: in the Table I closed loop it collides (see the README).
# The velocity steps equal (acceleration step) x dt, so eq. (5) maps vX and vY onto grid nodes exactly.
name: lcv-calibrated
role: lcv
dt: 0.5          # s, decision step (eq. 5)
gamma: 0.95      # discount (eq. 8 / 13)
grid:
  x_rel: [-40.0, 40.0, 41]   # m,   X_LCV - X_LKV
  y_rel: [-0.5, 4.5, 11]     # m,   Y_LCV - Y_LKV (LCV starts at +lane width)
  vx_rel: [-5.0, 5.0, 21]    # m/s, vX_LCV - vX_LKV
  vy_rel: [-1.5, 1.5, 9]     # m/s, vY_LCV
  v_int: [-7.0, 7.0, 15]     # m/s, own speed - target speed
actions:
  ax: [-4.0, 4.0, 9]
  ay: [-1.5, 1.5, 5]
weights:
  beta_safe_x: 0.04
  beta_safe_y: 0.25
  beta_comf_x: 0.2
  beta_comf_y: 0.2
  beta_int: 0.02
  beta_lc: 0.05
  beta_agg: 0.0
safety_eps: 0.01   # m^2 added under the safety cost's square root: finite at zero distance
solver:
  max_iter: 50
  eval_rtol: 1.0e-8
  tie_tol: 1.0e-9
