# A small sweep on the embedded default: the synthetic sequence run_tum.py generates
# (seed 7, 660 frames; made once into cache/), its first 120 frames, the Trust3R predictor
# with the three head-training seeds and the sensor noise model (no seeds: one run).
# 4 tasks; every scheme a predictor supports (trust3r: 10, sensor: uniform and sensor).
#
#   python -m slam.sweep benchmarks/sweeps/example.yaml --out outputs/sweep_example
sequences:
  - synthetic:7:660
predictors: [trust3r, sensor]
schemes: all
seeds: [0, 1, 2]
max_frames: 120
stride: 1
resolution: 320x240
config:            # PipelineConfig overrides, as in run_tum.py --config
  loops:
    enabled: true
