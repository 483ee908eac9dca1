stages:
  demos:
    cmd: python -m stages.demos
    deps:
      - stages/demos.py
      - stages/common.py
      - pipeline/demo_store.py
      - pipeline/io.py
      - pipeline/synthetic.py
      - pipeline/sources
      - safeset/conventions.py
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

artifacts:
  safeset:
    path: artifacts/safeset.zarr.zip
    type: model
    desc: >-
      Safe set of the embedded default's visuomotor BC policy (approach-and-grasp on the synthetic
      tabletop): 6-D h grid + gradient as one zarr zip store; load on the robot with safeset.load().
    labels:
      - safe-set
      - cbf
    meta:
      policy: artifacts/policy (BC policy of the policy stage)
      dataset: artifacts/demos.zarr (demos stage, source in params.yaml demos.source)
      schema: safeset.safeset v1
