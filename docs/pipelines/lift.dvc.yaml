# robosuite Lift, the paper's own task, as a second DVC pipeline: scripted demos from robosuite's physics ->
# demos -> sfm -> splat -> policy -> embed -> score -> grid -> evaluate (robosuite's OSC_POSE and physics).
#
# Copy it and its params into a folder of their own and run it there:
#
#   mkdir -p lift && cp docs/pipelines/lift.dvc.yaml lift/dvc.yaml && cp docs/pipelines/lift.params.yaml lift/params.yaml
#   dvc repro lift/dvc.yaml
#
# Every stage runs in lift/ (DVC's default wdir), reads lift/params.yaml and writes lift/inputs/ and
# lift/artifacts/. Kept out of the project's own pipeline: DVC reads every dvc.yaml in the repository, so a
# lift/dvc.yaml in the checkout would make the README's `dvc repro` collect and build Lift as well.
# lift.params.yaml is the root params.yaml with the settings the README's "robosuite Lift" section explains
# (tests/test_lift_pipeline.py checks both files: DVC parses this one, every command parses, and the params
# differ from the root's only where that test lists).
stages:
  robosuite_demos:
    cmd: python -m stages.robosuite_demos
    deps: [../stages/robosuite_demos.py, ../pipeline/robosuite_demos.py, ../pipeline/robosuite_world.py,
           ../pipeline/robosuite_objects.py]
    params: [robosuite_demos]
    outs:
      - inputs/lift.hdf5
      - inputs/lift.hdf5.truth.json
      - inputs/lift.hdf5.mask.png
    metrics:
      - artifacts/robosuite_demos/metrics.json:
          cache: false
  demos:
    cmd: python -m stages.demos
    deps: [../stages, ../pipeline, ../safeset, inputs/lift.hdf5, inputs/lift.hdf5.truth.json]
    params: [demos]
    outs:
      - artifacts/demos.zarr
    metrics:
      - artifacts/demos/metrics.json:
          cache: false
  sfm:
    cmd: python -m stages.sfm
    deps: [../stages, ../pipeline, ../safeset, artifacts/demos.zarr, inputs/lift.hdf5.mask.png]
    params: [sfm]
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
    deps: [../stages, ../pipeline, ../safeset, artifacts/demos.zarr, artifacts/sfm/points.ply,
           artifacts/sfm/alignment.json, artifacts/sfm/mask.png]
    params: [splat]
    outs:
      - artifacts/splat/splat.ply
      - artifacts/splat/compare:
          cache: false
    metrics:
      - artifacts/splat/metrics.json:
          cache: false
  policy:
    cmd: python -m stages.policy
    deps: [../stages, ../pipeline, ../safeset, artifacts/demos.zarr]
    params: [policy]
    outs:
      - artifacts/policy/model
    metrics:
      - artifacts/policy/metrics.json:
          cache: false
  embed:
    cmd: python -m stages.embed
    deps: [../stages, ../pipeline, ../safeset, artifacts/demos.zarr, artifacts/policy/model,
           artifacts/sfm/alignment.json, artifacts/splat/splat.ply, inputs/lift.hdf5.mask.png]
    params: [embed]
    outs:
      - artifacts/embed/recog.npz
      - artifacts/embed/embeddings.npz
    metrics:
      - artifacts/embed/metrics.json:
          cache: false
  score:
    cmd: python -m stages.score
    deps: [../stages, ../pipeline, ../safeset, artifacts/demos.zarr, artifacts/sfm/alignment.json,
           artifacts/splat/splat.ply, artifacts/embed/recog.npz, artifacts/policy/model]
    params: [score]
    outs:
      - artifacts/score/scores.npz
      - artifacts/score/score.json
    metrics:
      - artifacts/score/metrics.json:
          cache: false
  grid:
    cmd: python -m stages.grid
    deps: [../stages, ../pipeline, ../safeset, artifacts/score/scores.npz, artifacts/score/score.json]
    params: [grid]
    outs:
      - artifacts/safeset.zarr
      - artifacts/safeset.zarr.zip
    metrics:
      - artifacts/grid/metrics.json:
          cache: false
  evaluate:
    cmd: python -m stages.evaluate
    deps: [../stages, ../pipeline, ../safeset, artifacts/demos.zarr, artifacts/safeset.zarr, artifacts/policy/model,
           artifacts/splat/splat.ply, artifacts/embed/recog.npz]
    params: [evaluate]
    outs:
      - artifacts/eval/rollouts.json:
          cache: false
      - artifacts/eval/table.md:
          cache: false
    metrics:
      - artifacts/eval/metrics.json:
          cache: false
