# Resolved pipeline configuration; `run_tum.py --config` reads it back.
frontend:
  scheme: sensor
  scheme_options: {}
  levels:
  - stride: 8
    max_dist: 0.2
    iterations: 4
  - stride: 4
    max_dist: 0.08
    iterations: 3
  - stride: 4
    max_dist: 0.04
    iterations: 2
  max_normal_angle_deg: 60.0
  interpolate: true
  interp_max_jump: 0.05
  tangent_sigma: 0.16
  info_sigma_ref: 0.01
  normalise_absolute: false
  motion_prior: true
  motion_sigma_rot_deg: 1.0
  motion_sigma_trans: 0.01
  motion_prior_dt: 0.03333333333333333
  hole_fills: mask
  robust: huber
  robust_k: 1.345
  min_depth: 0.3
  min_inliers: 150
  min_inlier_fraction: 0.35
  max_condition: 10000000.0
  convergence_eps: 1.0e-05
  kf_min_overlap: 0.85
  kf_max_translation: 0.15
  kf_max_rotation_deg: 12.0
  orb_features: 500
  pnp_reprojection_px: 3.0
  pnp_min_inliers: 25
  sparse: auto
  sparse_trigger_m: 0.01
  sparse_trigger_deg: 1.0
  sparse_disagreement_m: 0.005
  sparse_disagreement_deg: 0.5
backend:
  factor: dense
  loop_robust: cauchy
  loop_robust_k: 3.0
  point_robust: null
  point_robust_k: 3.0
  info_scale: 0.034
  info_scale_absolute: 0.0026
  isam_relinearize_threshold: 0.01
  relinearize_skip: 1
  isam_extra_iterations: 2
  final_batch: true
  lm_max_iterations: 30
  lm_relative_error_tol: 1.0e-06
  prior_sigmas:
  - 1.0e-06
  - 1.0e-06
  max_points_per_edge: 2000
loops:
  enabled: true
  max_dist: 0.6
  max_angle_deg: 40.0
  min_gap: 6
  every: 2
  max_candidates: 3
  min_matches: 40
  min_inlier_fraction: 0.5
  max_rmse: 0.03
  levels:
  - stride: 8
    max_dist: 0.2
    iterations: 6
  - stride: 4
    max_dist: 0.08
    iterations: 4
  - stride: 4
    max_dist: 0.04
    iterations: 2
lost_sigma_rot: 0.05
lost_sigma_trans: 0.05
track_memory: false
stamp: depth
prefetch: 2
predict_threads: 1
workers: null
keyframe_stride: 2
covariances: true
frame_info_scale: 0.15
frame_info_scale_absolute: 0.063
