# The door-scene table at equal spp in the DF paper's protocol (6 events, no NEE/RR, BSDF fraction 0.3):
# configs/door.yaml with preset paper, every method, 256 spp (training on the first 33 %), 5 seeds. The
# paper's own comparison is at equal time (door-time-*.yaml); this is its equal-spp counterpart.
#   python -m harness publish --only door-paper
name: door-paper
preset: paper
scenes: [door]
methods: all
budget: {spp: 256}
spp_per_pass: 4
runs: 5
metrics:
  reference_spp: 65536
  checkpoints_spp: [32, 64, 128, 256]
