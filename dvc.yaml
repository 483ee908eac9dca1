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
