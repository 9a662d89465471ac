name: vapg-spp
scenes:
- door
methods:
- label: pt
  method: pt
  config: {}
- label: ppg
  method: ppg
  config: {}
- label: vapg
  method: vapg
  config: {}
budget_kind: spp
budget: 256
training_fraction: 0.33
runs: 3
base_seed: 0
width: null
height: null
scale: 1.0
spp_per_pass: 4
tracer:
  max_scattering_events: 6
  nee: false
  russian_roulette: false
method_defaults:
  bsdf_fraction: 0.3
reference_spp: 65536
checkpoints_spp: []
checkpoints_seconds: []
references: {}
save_snapshots: false
variant: null
source: /work/main/configs/vapg-spp.yaml
executor:
  type: local
probes: []
probe_view: true
probe_spp: 64
