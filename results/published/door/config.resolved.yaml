name: door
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
- label: df-l
  method: df-l
  config: {}
- label: df-n
  method: df-n
  config: {}
- label: df-l-nc
  method: df-l-nc
  config: {}
- label: npm
  method: npm
  config: {}
- label: nis
  method: nis
  config: {}
budget_kind: spp
budget: 256
training_fraction: 0.33
runs: 5
base_seed: 0
width: null
height: null
scale: 1.0
spp_per_pass: 4
tracer:
  max_scattering_events: 6
  nee: true
  russian_roulette: true
method_defaults: {}
reference_spp: 65536
checkpoints_spp:
- 32
- 64
- 128
- 256
checkpoints_seconds: []
references: {}
save_snapshots: false
variant: null
source: /work/main/configs/door.yaml
executor:
  type: local
probes: []
probe_view: true
probe_spp: 64
