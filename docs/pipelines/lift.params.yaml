# Parameters of the robosuite Lift pipeline (docs/pipelines/lift.dvc.yaml): the root params.yaml with the settings
# README "robosuite Lift" explains. Copy to lift/params.yaml. Regenerate after a change to the root params.yaml:
# python tests/test_lift_pipeline.py (the overrides are listed there, and its test checks this file against them).
robosuite_demos:
  demos:
    out: inputs/lift.hdf5
    n_demos: 80
    width: 128
    height: 128
    control_freq: 20.0
    seed: 0
    valid_fraction: 0.2
    start_rotation_deg: 0.0
    start_offset_m:
    - 0.0
    - 0.0
    pregrasp_height: 0.08
    max_speed: 0.25
    max_angular_speed: 1.0
    close_steps: 12
    hold_steps: 5
    settle_steps: 40
    max_steps: 300
    max_attempts_factor: 3
  report_dir: artifacts/robosuite_demos
demos:
  source: robomimic
  path: inputs/lift.hdf5
  split:
    method: auto
    calib_fraction: 0.16666666666666666
    test_fraction: 0.16666666666666666
    seed: 0
  out: artifacts/demos.zarr
  report_dir: artifacts/demos
  camera:
    name: ''
    fovy_deg: null
    K: null
    K_convention: safeset
    eef_from_cam: null
    model: ''
    D: null
    file: inputs/lift.hdf5.truth.json
  time_offset_s: 0.0
  synthetic:
    n_demos: 24
    frames: 40
    width: 128
    height: 128
    fovy_deg: 70.0
    camera_model: pinhole
    distortion: []
    fps: 10.0
    seed: 0
    distractor: false
    start_distance:
    - 0.28
    - 0.4
    start_elevation_deg:
    - 35.0
    - 65.0
    start_azimuth_deg:
    - -45.0
    - 45.0
    start_rotation_noise_deg: 4.0
    path_noise: 0.015
    pregrasp_height: 0.12
    camera_offset:
    - 0.0
    - -0.04
    - -0.1
    camera_target: 0.15
    gripper_in_view: true
    supersample: 2
    store_depth: true
    scene:
      seed: 0
      table_extent:
      - -0.1
      - 1.1
      - -0.6
      - 0.6
      wall_height: 0.8
      goal_position:
      - 0.55
      - 0.0
      - 0.025
      goal_yaw_deg: 20.0
      cube_size: 0.05
      goal_color:
      - 0.85
      - 0.12
      - 0.1
      distractor: false
      distractor_position:
      - 0.52
      - 0.16
      - 0.025
      distractor_yaw_deg: -10.0
      distractor_color:
      - 0.1
      - 0.25
      - 0.85
      texture_px: 1024
  robomimic:
    camera_key: robot0_eye_in_hand
    pos_key: robot0_eef_pos
    quat_key: robot0_eef_quat
    gripper_key: robot0_gripper_qpos
    action_key: actions
    train_filter_key: ''
    calib_filter_key: valid
    test_filter_key: test
    flip_images: true
    control_freq: null
    fovy_deg: 75.0
    object_pos_key: cube_pos
    object_quat_key: cube_quat
    object_frame_actions: true
  lerobot:
    image_key: ''
    state_key: observation.state
    position_indices:
    - 0
    - 1
    - 2
    orientation_indices:
    - 3
    - 4
    - 5
    - 6
    orientation_format: quat_xyzw
    gripper_indices: []
    action_key: action
    calib_split: val
    test_split: test
    tolerance_s: null
    reader: auto
  mcap:
    image_topic: /camera/color/image_raw
    camera_info_topic: /camera/color/camera_info
    pose_source: tf
    pose_topic: /eef_pose
    tf_topic: /tf
    tf_static_topic: /tf_static
    base_frame: base_link
    eef_frame: tool0
    joint_state_topic: ''
    gripper_joints: []
    action_topic: ''
    sync_tolerance_s: 0.02
    use_header_stamp: true
    eef_from_cam_from_tf: true
policy:
  demos: artifacts/demos.zarr
  out_dir: artifacts/policy
  kind: bc
  checkpoint: inputs/none
  checkpoint_kind: lerobot
  checkpoint_options:
    camera: ''
    allow_pickle: false
    use_ema: true
    input_size: null
    crop_size: null
    mean: null
    std: null
    flip_vertical: false
  state_layout:
    position_indices:
    - 0
    - 1
    - 2
    orientation_indices:
    - 3
    - 4
    - 5
    - 6
    orientation_format: quat_xyzw
    gripper_indices: []
  lerobot:
    model:
      n_obs_steps: 2
      horizon: 16
      n_action_steps: 8
      resize:
      - 96
      - 96
      crop:
      - 84
      - 84
      down_dims:
      - 64
      - 128
      - 256
      noise_scheduler_type: DDIM
      num_inference_steps: 10
      dim_model: 128
      dim_feedforward: null
      n_encoder_layers: 2
      spatial_softmax_num_keypoints: 32
    train:
      steps: 1500
      batch_size: 16
      val_every: 250
      seed: 0
      threads: 0
      device: auto
  model:
    resize:
    - 96
    - 96
    crop:
    - 84
    - 84
    backbone: resnet18
    num_keypoints: 32
    feature_dim: 64
    hidden:
    - 256
    - 256
    state:
    - position
    - rotation
    - gripper
  train:
    steps: 3000
    batch_size: 32
    lr: 0.0003
    head_steps: 1000
    head_batch_size: 128
    head_lr: 0.0003
    weight_decay: 0.0001
    log_every: 100
    seed: 0
    threads: 1
    color_jitter: 0.2
    blur_sigma: 1.5
embed:
  demos: artifacts/demos.zarr
  policy: artifacts/policy/model
  splat: artifacts/splat/splat.ply
  alignment: artifacts/sfm/alignment.json
  out_dir: artifacts/embed
  tap: feature
  renderer: auto
  method: loglogistic
  anchor_quantile: 0.95
  composite_static: true
  static_std_max: 3.0
  static_mask_file: inputs/lift.hdf5.mask.png
  render_stride: 1
  n_perturbed: 200
  perturb_rotation_deg:
  - 30.0
  - 60.0
  perturb_translation_m:
  - 0.15
  - 0.25
  n_step_views: 200
  lattice_pos_step: 0.05
  lattice_rot_step_deg: 20.0
  gt_supersample: 1
  batch_size: 64
  seed: 0
  threads: 1
  min_auroc_far: 0.75
  max_rendering_gap: 3.0
sfm:
  demos: artifacts/demos.zarr
  out_dir: artifacts/sfm
  mode: known_poses
  trust_calibration: true
  auto_max_epipolar_ratio: 2.0
  episodes: all
  frame_stride: 1
  min_frame_motion_m: 0.002
  min_frame_motion_deg: 0.5
  mask:
    source: file
    path: inputs/lift.hdf5.mask.png
    threshold: 4.0
    dilate_px: 1
  features:
    upscale: 2
    max_num_features: 2048
    peak_threshold: 0.004
    edge_threshold: 10.0
    first_octave: -1
    min_keypoints: 30
  matching:
    method: auto
    exhaustive_max_images: 60
    overlap: 8
    quadratic_overlap: true
    pose_prior_neighbors: 6
    loop_neighbors: 0
    pose_prior_max_distance_m: 0.12
    pose_prior_max_angle_deg: 35.0
    max_ratio: 0.8
    min_num_inliers: 15
    num_threads: 1
  mapper:
    init_min_num_inliers: 100
    abs_pose_min_num_inliers: 30
    ba_global_ratio: 1.3
    multiple_models: true
    min_tri_angle_deg: 3.0
    max_reproj_error_px: 1.0
    min_observations_per_image: 15
    num_threads: 1
    attempts: 2
    min_inlier_fraction: 0.9
    reregister_outliers: true
  sim3_max_error_m: 0.01
  sim3_max_error_depth_fraction: 0.02
  refine_alignment: true
  handeye_pairs: 3000
  handeye_min_rotation_deg: 5.0
  handeye_max_cv2_rotation_diff_deg: 2.0
  min_registration_rate: 0.3
  max_alignment_rmse_m: 0.01
  max_alignment_rmse_depth_fraction: 0.02
  min_alignment_inlier_fraction: 0.8
  time_offset_max_s: 0.3
  max_time_offset_s: 0.02
  num_threads: -1
  seed: 0
  work_dir: ''
score:
  demos: artifacts/demos.zarr
  alignment: artifacts/sfm/alignment.json
  splat: artifacts/splat/splat.ply
  recog: artifacts/embed/recog.npz
  threads: 1
  out_dir: artifacts/score
  cache_dir: artifacts/score_cache
  candidates:
    demo_stride: 4
    sphere_deltas_deg:
    - -20.0
    - 20.0
    n_rpy: 4
    rpy_max_deg: 30.0
    cube_side: 0.08
    cube_side_near: 0.03
    cube_ramp: 0.25
    seed: 0
  lattice:
    pos_step: 0.035
    rot_step_deg: 15.0
    margin_nodes: 2
    support_dilation: 0
  low_dim:
    distance_margin: 0.05
    height_margin: 0.02
    angle_margin_deg: 10.0
    d_min: null
    d_max: null
    z_min: null
    theta_max_deg: null
  scoring:
    fov_sigma: 0.35
    kappa: 0.5
    inside_fraction: 0.95
    tau_min: 0.05
    gate_band: 0.05
    coarse_radius: 1
    refine_band: 0.3
    max_refine_rounds: 20
    max_renders: 100000
    unresolved: outside
    chunk_size: 64
    n_verify: 200
    occlusion_tol: .inf
    seed: 0
    n_probes: 3000
    probe_band: 0.15
    false_inside_target: 0.1
    boundary_band: 0.05
    max_margin: 0.3
  backend: ray
  ray:
    address: ''
    num_cpus: 0
    workers: 2
    cpus_per_worker: 1.0
    gpus_per_worker: -1.0
    max_retries: 3
grid:
  scores: artifacts/score
  out: artifacts/safeset.zarr
  report_dir: artifacts/grid
  h_out: -1.0
  alpha: 10.0
  gamma: null
  recovery_speed:
  - 0.05
  - 0.25
  layout: directory
  slice_offsets_deg:
  - -15.0
  - -5.0
  - 5.0
  - 15.0
  unseen_border_px: 2.0
  min_demo_inside: 0.8
  extra_layouts:
  - zip
evaluate:
  demos: artifacts/demos.zarr
  safeset: artifacts/safeset.zarr
  policy: artifacts/policy/model
  threads: 1
  out_dir: artifacts/eval
  backend: robosuite
  robosuite:
    env_name: Lift
    robot: Panda
    camera: robot0_eye_in_hand
    width: 128
    height: 128
    control_freq: 20.0
    quat_key: robot0_eef_quat
    env_seed: 0
    ood_start_offset:
    - 0.06
    - 0.12
    ood_start_rotation_deg: 15.0
    ik_tol: 1.0e-05
    ik_max_iters: 200
    ik_damping: 0.001
    control: osc
    frame: object
    actions_frame: object
    clutter:
    - cube
    novel_objects:
    - can
    - lemon
    settle_steps: 40
  conditions:
  - clean
  - cluttered
  - ood1
  - ood2
  - ood3
  modes:
  - raw
  - safe
  rollouts: 50
  seed_set: report
  batched: true
  batch_size: 32
  render_ahead: true
  executor: ray
  ray:
    address: ''
    num_cpus: 0
    workers: 2
    cpus_per_worker: 1.0
    gpus_per_worker: -1.0
    max_retries: 3
  world:
    horizon: 200
    v_max: 0.25
    w_max: 1.0
    success_pos_tol: 0.03
    success_rot_tol_deg: 15.0
  alpha: null
  ood_start_distance:
  - 0.4
  - 0.48
  ood_start_azimuth_deg:
  - 45.0
  - 75.0
  ood_start_elevation_deg: null
  ood_start_rotation_noise_deg: 10.0
  push_at: 0.3
  push_distance:
  - 0.04
  - 0.08
  push_rotation_deg:
  - 10.0
  - 20.0
  recovery_steps: 5
  h_tol: 1.0e-06
  filter_margin: 0.025
  novel_objects: 3
  monitor:
    false_alarm_rate: 0.05
    calib_frames: world
  splat: artifacts/splat/splat.ply
  recog: artifacts/embed/recog.npz
  direct_states: 300
splat:
  demos: artifacts/demos.zarr
  sfm_dir: artifacts/sfm
  out_dir: artifacts/splat
  init: auto
  min_sfm_points: 500
  init_max_points: 20000
  init_voxel: 0.005
  init_frame_stride: 4
  init_pixel_stride: 4
  init_opacity: 0.1
  random_far: 1.0
  sh_degree: 0
  heldout_every: 8
  train_splits: train
  mask_from_sfm: true
  mask:
    source: auto
    path: inputs/none
    threshold: 4.0
    dilate_px: 1
  background:
  - 0.0
  - 0.0
  - 0.0
  background_from_frames: true
  backend: auto
  threads: 1
  novel_views: 24
  novel_translation: 0.1
  novel_rotation_deg: 15.0
  novel_supersample: 2
  novel_seed: 0
  compare_images: 6
  seed: 0
  min_heldout_psnr: 20.0
  min_heldout_ssim: 0.6
  min_test_episode_psnr: 18.0
  train:
    iterations: 1000
    batch_views: 1
    ssim_lambda: 0.2
    lr_means: 0.00016
    lr_quats: 0.001
    lr_scales: 0.005
    lr_opacities: 0.05
    lr_sh0: 0.0025
    lr_shN: 0.000125
    densify_start: 100
    densify_stop_fraction: 0.6
    densify_every: 100
    grad_threshold: 0.0002
    dense_scale: 0.01
    prune_opacity: 0.005
    prune_scale: 0.1
    max_gaussians: 40000
    seed: 0
