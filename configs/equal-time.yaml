# make reproduce, part 2: the same scenes and methods at equal time (training included in the budget).
# Sized with equal-spp.yaml for about 90 minutes of `make reproduce` on a 2-core CPU: 10 s per cell,
# 2 runs (8 methods x 7 scenes x 2 runs = 112 cells). Equal-time costs are the machine's own: on this
# CPU a neural guide's pass costs ~10x a PT pass, so short budgets favour PT; longer budgets:
#   python -m harness run configs/equal-time.yaml --set budget.seconds=60 --set runs=3 --set name=equal-time-60
#   (configs/door-time.yaml: the door scene alone at 60 s, 5 seeds)
name: equal-time
preset: practical
scenes: [cornell-box, cornell-glossy, door, door-diffuse, corridor, sky-window, furnace]
methods: all               # every registered method (methods/__init__.py); {all: true, except: [...]} to skip some
budget: {seconds: 10}
spp_per_pass: 16
runs: 2
metrics:
  reference_spp: 8192
  checkpoints_seconds: [1, 2, 5, 10]
