# What DF should learn from when NEE is on: the tracer's record target (what a training record's Li
# holds of the next vertex's emission) switched with everything else fixed. Practical preset (NEE +
# MIS + RR), half resolution, equal spp, 3 seeds; PT and PPG as the fixed points (PT ignores records).
#   python -m harness run configs/df-nee-targets.yaml --set name=df-nee-weighted
#   python -m harness run configs/df-nee-targets.yaml --set name=df-nee-full --set tracer.record_target=full
#   python -m harness run configs/df-nee-targets.yaml --set name=df-nee-indirect --set tracer.record_target=indirect
# weighted (default): MIS-weighted emission, as rendered; full: unweighted emission at the next vertex;
# indirect: none of the next vertex's emission (NEE is taken to own direct light).
name: df-nee-targets
preset: practical
scenes: [door, corridor]
methods: [pt, ppg, df-l]
budget: {spp: 128}
spp_per_pass: 4
scale: 0.5
runs: 3
tracer: {record_target: weighted}
metrics:
  reference_spp: 16384
