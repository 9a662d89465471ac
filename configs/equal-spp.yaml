# make reproduce, part 1: every registered method at equal spp on the door (the built-in scene closest
# to the DF paper's set), practical preset (NEE + MIS + RR), 256 spp per cell (the guides train on the
# first third, long enough to learn: at 64 spp their tables showed mostly the first passes), 2 seeds
# (the paired ratio to PT needs two). Sized with equal-time.yaml so that `make reproduce` (both parts,
# the fresh 16384-spp reference included) fits 60 minutes on a 2-core CPU: a neural cell here costs
# 40-120 s on a fast 2-core VM and about 3x that on a slow one (docs/measurements.md, "make
# reproduce"). The corridor too (about 12 minutes more on the fast VM), or the other built-in scenes:
#   python -m harness run configs/equal-spp.yaml --set 'scenes=[door, corridor]' --set name=equal-spp-2
#   python -m harness run configs/equal-spp.yaml --set 'scenes=[cornell-box, cornell-glossy, door-diffuse, sky-window, furnace]'
# Paper scale (DF protocol: 6 events, no NEE/RR, BSDF fraction 0.3, 10 runs; 4x resolution):
#   python -m harness run configs/equal-spp.yaml --set preset=paper --set scale=4 --set runs=10
name: equal-spp
preset: practical
scenes: [door]
methods: all               # every registered method (methods/__init__.py); {all: true, except: [...]} to skip some
budget: {spp: 256}
spp_per_pass: 4
runs: 2
metrics:
  reference_spp: 16384
  checkpoints_spp: [32, 64, 128, 256]
