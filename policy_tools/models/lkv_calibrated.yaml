# The LKV MDP with the SDP weights calibrated to real drivers (policy-tools calibrate, 5 grouped
# folds of the 30 unique NGSIM interactions: safety x4, comfort 1;
# held-out replay position RMSE 2.40 m against 3.71 m for the
# hand-picked defaults).  Not the default: in the Table I closed loop it collides (see the README).
# The velocity steps equal (acceleration step) x dt, so eq. (5) maps vX and vY onto grid nodes exactly.
name: lkv-calibrated
role: lkv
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
weights:
  alpha_safe_x: 0.04
  alpha_safe_y: 0.25
  alpha_comf: 1.0
  alpha_int: 0.02
  alpha_agg: 0.0
safety_eps: 0.01   # m^2 added under the safety cost's square root: finite at zero distance
solver:
  max_iter: 50
  eval_rtol: 1.0e-8
  tie_tol: 1.0e-9
