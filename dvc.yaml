stages:
  demos:
    cmd: python -m stages.demos
    deps:
      - stages/__init__.py
      - stages/demos.py
      - stages/common.py
      - pipeline/__init__.py
      - pipeline/camera.py
      - pipeline/images.py
      - pipeline/demo_store.py
      - pipeline/timing.py
      - pipeline/io.py
      - pipeline/synthetic.py
      - pipeline/sources
      - safeset
      - ${demos.path}
      - ${demos.camera.file}
      - pipeline/state_layout.py
    params:
      - demos
    outs:
      - artifacts/demos.zarr
      - artifacts/demos/scene
    metrics:
      - artifacts/demos/metrics.json:
          cache: false
    plots:
      - artifacts/demos/preview.png:
          cache: false
  policy:
    cmd: python -m stages.policy
    deps:
      - stages/__init__.py
      - stages/policy.py
      - stages/common.py
      - pipeline/__init__.py
      - pipeline/policy.py
      - pipeline/lerobot_policy.py
      - pipeline/lerobot_train.py
      - pipeline/encoders
      - pipeline/demo_store.py
      - pipeline/io.py
      - safeset
      - artifacts/demos.zarr
      - ${policy.checkpoint}
      - pipeline/state_layout.py
    params:
      - policy
    outs:
      - artifacts/policy/model
    metrics:
      - artifacts/policy/metrics.json:
          cache: false
    plots:
      - artifacts/policy/loss_train.csv:
          cache: false
          x: step
          y: train_loss
      - artifacts/policy/loss_val.csv:
          cache: false
          x: step
          y: val_loss
  embed:
    cmd: python -m stages.embed
    deps:
      - stages/__init__.py
      - stages/embed.py
      - stages/common.py
      - pipeline/__init__.py
      - pipeline/camera.py
      - pipeline/images.py
      - pipeline/recog.py
      - pipeline/encoders
      - pipeline/policy.py
      - pipeline/candidates.py
      - pipeline/goal.py
      - pipeline/demo_store.py
      - pipeline/io.py
      - pipeline/alignment.py
      - pipeline/sim3.py
      - pipeline/synthetic.py
      - pipeline/splat
      - safeset
      - artifacts/demos.zarr
      - artifacts/policy/model
      - artifacts/sfm/alignment.json
      - artifacts/splat/splat.ply
      - pipeline/lerobot_policy.py
      - pipeline/state_layout.py
      - pipeline/masks.py
      - ${embed.static_mask_file}
    params:
      - embed
    outs:
      - artifacts/embed/recog.npz
      - artifacts/embed/embeddings.npz
    metrics:
      - artifacts/embed/metrics.json:
          cache: false
    plots:
      - artifacts/embed/d2_hist.png:
          cache: false
  sfm:
    cmd: python -m stages.sfm
    deps:
      - stages/__init__.py
      - stages/sfm.py
      - stages/common.py
      - pipeline/__init__.py
      - pipeline/camera.py
      - pipeline/images.py
      - pipeline/sfm
      - pipeline/sim3.py
      - pipeline/masks.py
      - pipeline/demo_store.py
      - pipeline/timing.py
      - pipeline/io.py
      - pipeline/alignment.py
      - safeset
      - artifacts/demos.zarr
      - ${sfm.mask.path}
    params:
      - sfm
    outs:
      - artifacts/sfm/model
      - artifacts/sfm/points.ply
      - artifacts/sfm/alignment.json
      - artifacts/sfm/mask.png
    metrics:
      - artifacts/sfm/metrics.json:
          cache: false
  splat:
    cmd: python -m stages.splat
    deps:
      - stages/__init__.py
      - stages/splat.py
      - stages/common.py
      - pipeline/__init__.py
      - pipeline/camera.py
      - pipeline/images.py
      - pipeline/splat
      - pipeline/masks.py
      - pipeline/demo_store.py
      - pipeline/io.py
      - pipeline/alignment.py
      - pipeline/sim3.py
      - pipeline/synthetic.py
      - safeset
      - artifacts/demos.zarr
      - artifacts/sfm/points.ply
      - artifacts/sfm/alignment.json
      - artifacts/sfm/mask.png
      - ${splat.mask.path}
    params:
      - splat
    outs:
      - artifacts/splat/splat.ply
    metrics:
      - artifacts/splat/metrics.json:
          cache: false
    plots:
      - artifacts/splat/compare:
          cache: false
      - artifacts/splat/training.csv:
          cache: false
          x: iteration
          y: loss
  score:
    cmd: python -m stages.score
    deps:
      - stages/__init__.py
      - stages/score.py
      - stages/common.py
      - pipeline/__init__.py
      - pipeline/camera.py
      - pipeline/images.py
      - pipeline/candidates.py
      - pipeline/scoring.py
      - pipeline/calibration.py
      - pipeline/goal.py
      - pipeline/views.py
      - pipeline/recog.py
      - pipeline/encoders
      - pipeline/policy.py
      - pipeline/splat
      - pipeline/synthetic.py
      - pipeline/demo_store.py
      - pipeline/io.py
      - pipeline/parallel.py
      - pipeline/alignment.py
      - pipeline/sim3.py
      - safeset
      - artifacts/demos.zarr
      - artifacts/sfm/alignment.json
      - artifacts/splat/splat.ply
      - artifacts/embed/recog.npz
      - artifacts/policy/model
      - pipeline/lerobot_policy.py
      - pipeline/state_layout.py
    params:
      - score
    outs:
      - artifacts/score/scores.npz
      - artifacts/score/score.json
    metrics:
      - artifacts/score/metrics.json:
          cache: false
  grid:
    cmd: python -m stages.grid
    deps:
      - stages/__init__.py
      - stages/grid.py
      - stages/common.py
      - pipeline/__init__.py
      - pipeline/scoring.py
      - pipeline/calibration.py
      - pipeline/candidates.py
      - pipeline/io.py
      - safeset
      - artifacts/score/scores.npz
      - artifacts/score/score.json
      - artifacts/score/metrics.json
    params:
      - grid
    outs:
      - artifacts/safeset.zarr
      - artifacts/safeset.zarr.zip
    metrics:
      - artifacts/grid/metrics.json:
          cache: false
    plots:
      - artifacts/grid/slices.png:
          cache: false
  evaluate:
    cmd: python -m stages.evaluate
    deps:
      - stages/__init__.py
      - stages/evaluate.py
      - stages/score.py
      - stages/common.py
      - pipeline/__init__.py
      - pipeline/camera.py
      - pipeline/images.py
      - pipeline/world.py
      - pipeline/robosuite_world.py
      - pipeline/robosuite_objects.py
      - pipeline/synthetic.py
      - pipeline/policy.py
      - pipeline/lerobot_policy.py
      - pipeline/monitor.py
      - pipeline/parallel.py
      - pipeline/scoring.py
      - pipeline/calibration.py
      - pipeline/candidates.py
      - pipeline/goal.py
      - pipeline/views.py
      - pipeline/recog.py
      - pipeline/encoders
      - pipeline/splat
      - pipeline/demo_store.py
      - pipeline/sources/common.py
      - pipeline/sources/synthetic.py
      - pipeline/io.py
      - pipeline/alignment.py
      - pipeline/sim3.py
      - safeset
      - artifacts/demos.zarr
      - artifacts/safeset.zarr
      - artifacts/policy/model
      - artifacts/splat/splat.ply
      - artifacts/embed/recog.npz
      - pipeline/state_layout.py
    params:
      - evaluate
    outs:
      - artifacts/eval/table.md:
          cache: false
      - artifacts/eval/rollouts.json:
          cache: false
    metrics:
      - artifacts/eval/metrics.json:
          cache: false
    plots:
      - artifacts/eval/rollouts_clean.png:
          cache: false
      - artifacts/eval/rollouts_cluttered.png:
          cache: false
      - artifacts/eval/rollouts_ood1.png:
          cache: false
      - artifacts/eval/rollouts_ood2.png:
          cache: false
      - artifacts/eval/rollouts_ood3.png:
          cache: false

artifacts:
  safeset:
    path: artifacts/safeset.zarr.zip
    type: model
    desc: >-
      Safe set of the embedded default's visuomotor BC policy (approach-and-grasp on the synthetic
      tabletop): 6-D grid of the recognizability factor rho plus the camera, goal and constraints the runtime
      evaluates h from (schema v2), as one zarr zip store; load on the robot with safeset.load().
    labels:
      - safe-set
      - cbf
    meta:
      policy: artifacts/policy (BC policy of the policy stage)
      dataset: artifacts/demos.zarr (demos stage, source in params.yaml demos.source)
      schema: safeset.safeset v2
