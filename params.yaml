# Parameters of every stage. Each section mirrors the stage's config dataclass one to one;
# `python -m stages.<name> --help` documents every key. Regenerate defaults with scripts/dump_params.py.
demos:
  source: synthetic
  path: ''
  heldout_fraction: 0.2
  split_seed: 0
  out: artifacts/demos.zarr
  report_dir: artifacts/demos
  camera:
    name: ''
    fovy_deg: null
    K: null
    eef_from_cam: null
  synthetic:
    n_demos: 12
    frames: 40
    width: 128
    height: 128
    fovy_deg: 70.0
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
    filter_key: ''
    heldout_filter_key: valid
    flip_images: true
    control_freq: null
    fovy_deg: 75.0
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
    heldout_split: val
    tolerance_s: null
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

