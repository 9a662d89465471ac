# A quick sweep to try the harness: two scenes, PT, equal spp.
name: smoke
preset: practical
scenes: [cornell-box, furnace]
methods: [pt]
budget: {spp: 32}
spp_per_pass: 8
runs: 2
width: 48
height: 48
metrics:
  reference_spp: 1024
  checkpoints_spp: [8, 16, 32]
