# Several safe sets the DVC way: one pipeline per scene, fanned out by a DVC `matrix`.
#
# Copy this file to a folder of its own as `dvc.yaml` (e.g. `mkdir scenes && cp docs/pipelines/scenes.dvc.yaml
# scenes/dvc.yaml`) and run `dvc repro scenes/dvc.yaml` (or one scene: `dvc repro 'scenes/dvc.yaml:grid@1'`).
# Each item of the matrix is one synthetic scene (its texture and demos drawn with that seed); its artifacts
# go under artifacts/scenes/<seed>/. The stages run from the repository root (wdir) with the root params.yaml
# as every stage's defaults, and the flags below move each scene's inputs and outputs. `dvc metrics show`
# then lists every scene's metrics side by side. Kept out of the project's own pipeline (DVC reads every
# dvc.yaml in the repository: `dvc status` would list these stages as not yet run).
# tests/test_dvc_matrix.py checks that DVC expands this file and that every command parses.
stages:
  demos:
    matrix:
      seed: [1, 2]
    wdir: ..
    cmd: >-
      python -m stages.demos --synthetic.seed ${item.seed} --synthetic.scene.seed ${item.seed}
      --out artifacts/scenes/${item.seed}/demos.zarr --report-dir artifacts/scenes/${item.seed}/demos
    deps: [stages, pipeline, safeset]
    params: [demos]
    outs:
      - artifacts/scenes/${item.seed}/demos.zarr
      - artifacts/scenes/${item.seed}/demos
  sfm:
    matrix:
      seed: [1, 2]
    wdir: ..
    cmd: >-
      python -m stages.sfm --demos artifacts/scenes/${item.seed}/demos.zarr
      --out-dir artifacts/scenes/${item.seed}/sfm
    deps:
      - stages
      - pipeline
      - safeset
      - artifacts/scenes/${item.seed}/demos.zarr
    params: [sfm]
    outs:
      - artifacts/scenes/${item.seed}/sfm
  splat:
    matrix:
      seed: [1, 2]
    wdir: ..
    cmd: >-
      python -m stages.splat --demos artifacts/scenes/${item.seed}/demos.zarr
      --sfm-dir artifacts/scenes/${item.seed}/sfm --out-dir artifacts/scenes/${item.seed}/splat
    deps:
      - stages
      - pipeline
      - safeset
      - artifacts/scenes/${item.seed}/demos.zarr
      - artifacts/scenes/${item.seed}/sfm
    params: [splat]
    outs:
      - artifacts/scenes/${item.seed}/splat
  policy:
    matrix:
      seed: [1, 2]
    wdir: ..
    cmd: >-
      python -m stages.policy --demos artifacts/scenes/${item.seed}/demos.zarr
      --out-dir artifacts/scenes/${item.seed}/policy
    deps:
      - stages
      - pipeline
      - safeset
      - artifacts/scenes/${item.seed}/demos.zarr
    params: [policy]
    outs:
      - artifacts/scenes/${item.seed}/policy
  embed:
    matrix:
      seed: [1, 2]
    wdir: ..
    cmd: >-
      python -m stages.embed --demos artifacts/scenes/${item.seed}/demos.zarr
      --policy artifacts/scenes/${item.seed}/policy/model --splat artifacts/scenes/${item.seed}/splat/splat.ply
      --alignment artifacts/scenes/${item.seed}/sfm/alignment.json --out-dir artifacts/scenes/${item.seed}/embed
    deps:
      - stages
      - pipeline
      - safeset
      - artifacts/scenes/${item.seed}/demos.zarr
      - artifacts/scenes/${item.seed}/policy
      - artifacts/scenes/${item.seed}/splat
      - artifacts/scenes/${item.seed}/sfm
    params: [embed]
    outs:
      - artifacts/scenes/${item.seed}/embed
  score:
    matrix:
      seed: [1, 2]
    wdir: ..
    cmd: >-
      python -m stages.score --demos artifacts/scenes/${item.seed}/demos.zarr
      --alignment artifacts/scenes/${item.seed}/sfm/alignment.json --splat artifacts/scenes/${item.seed}/splat/splat.ply
      --recog artifacts/scenes/${item.seed}/embed/recog.npz --out-dir artifacts/scenes/${item.seed}/score
      --cache-dir artifacts/scenes/${item.seed}/score_cache
    deps:
      - stages
      - pipeline
      - safeset
      - artifacts/scenes/${item.seed}/demos.zarr
      - artifacts/scenes/${item.seed}/sfm
      - artifacts/scenes/${item.seed}/splat
      - artifacts/scenes/${item.seed}/embed
      - artifacts/scenes/${item.seed}/policy
    params: [score]
    outs:
      - artifacts/scenes/${item.seed}/score
  grid:
    matrix:
      seed: [1, 2]
    wdir: ..
    cmd: >-
      python -m stages.grid --scores artifacts/scenes/${item.seed}/score
      --out artifacts/scenes/${item.seed}/safeset.zarr --report-dir artifacts/scenes/${item.seed}/grid
    deps:
      - stages
      - pipeline
      - safeset
      - artifacts/scenes/${item.seed}/score
    params: [grid]
    outs:
      - artifacts/scenes/${item.seed}/safeset.zarr
      - artifacts/scenes/${item.seed}/safeset.zarr.zip
    metrics:
      - artifacts/scenes/${item.seed}/grid/metrics.json:
          cache: false
