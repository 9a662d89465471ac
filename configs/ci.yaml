# CI regression sweep: tiny, fixed seeds, a few minutes on 2 cores. Thresholds: configs/ci-thresholds.yaml
# (make thresholds). Every registered method belongs here once it lands.
name: ci
preset: practical
scenes: [cornell-glossy, door, furnace]
methods: all               # every registered method (methods/__init__.py); {all: true, except: [...]} to skip some
budget: {spp: 32}
spp_per_pass: 8
runs: 3                    # the gate is the median of the three (harness/checks/regress.py: heavy tails)
base_seed: 0
width: 48
height: 32
metrics:
  reference_spp: 2048
  probe_view: false        # the gate judges relMSE; the learned-distribution view would add ~1 s per cell
