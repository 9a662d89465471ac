# make reproduce, part 1: every built-in scene and every registered method at equal spp.
# Paper scale (DF protocol: 6 events, no NEE/RR, BSDF fraction 0.3, 10 runs; 4x resolution):
#   python -m harness run configs/equal-spp.yaml --set preset=paper --set scale=4
name: equal-spp
preset: practical
scenes: [cornell-box, cornell-glossy, door, door-diffuse, corridor, sky-window, furnace]
methods: all               # every registered method (methods/__init__.py); {all: true, except: [...]} to skip some
budget: {spp: 256}
spp_per_pass: 16
runs: 3
metrics:
  reference_spp: 8192
  checkpoints_spp: [16, 32, 64, 128, 256]
