# make reproduce, part 2: every registered method at equal time on the door, 60 s per cell with
# training included (30 % of it), practical preset, 2 seeds: 8 methods x 2 runs x 60 s, about 17 minutes,
# the rest of `make reproduce`'s 60 minutes going to part 1 and the references. Equal-time costs are the
# machine's own (the table says which CPU); the published tables (results/published/) hold the longer
# budgets, 120 s and 600 s in the DF paper's protocol, 3 seeds. More scenes or seeds:
#   python -m harness run configs/equal-time.yaml --set 'scenes=[door, corridor]' --set runs=3 --set name=equal-time-3
name: equal-time
preset: practical
scenes: [door]
methods: all               # every registered method (methods/__init__.py); {all: true, except: [...]} to skip some
budget: {seconds: 60}
spp_per_pass: 16
runs: 2
metrics:
  reference_spp: 16384
  checkpoints_seconds: [7.5, 15, 30, 60]
