# make reproduce, part 1: every built-in scene and every registered method at equal spp.
# Sized so that `make reproduce` (both parts, fresh references included) fits about 90 minutes on a
# 2-core CPU: 64 spp per cell (training on the first third), 2 runs. The neural methods' cells cost
# tens of times a PT cell there, so 256 spp x 3 runs took hours.
# Larger, closer to the papers' budgets:
#   python -m harness run configs/equal-spp.yaml --set budget.spp=256 --set runs=3 --set name=equal-spp-256
# Paper scale (DF protocol: 6 events, no NEE/RR, BSDF fraction 0.3, 10 runs; 4x resolution):
#   python -m harness run configs/equal-spp.yaml --set preset=paper --set scale=4 --set budget.spp=256 --set runs=10
name: equal-spp
preset: practical
scenes: [cornell-box, cornell-glossy, door, door-diffuse, corridor, sky-window, furnace]
methods: all               # every registered method (methods/__init__.py); {all: true, except: [...]} to skip some
budget: {spp: 64}
spp_per_pass: 16
runs: 2
metrics:
  reference_spp: 8192
  checkpoints_spp: [16, 32, 64]
