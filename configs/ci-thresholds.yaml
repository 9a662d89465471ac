# relMSE thresholds for ci.yaml: mean + max(3.0*std, 0.25*mean) over 6 seeds (base seed 1000+), regenerate with `make thresholds`
cornell-glossy:
  pt:
    mean: 0.02679373422385641
    seeds: 6
    std: 0.003921560518681538
    threshold: 0.038558415779901024
door:
  pt:
    mean: 0.28607815864336494
    seeds: 6
    std: 0.03852471346139425
    threshold: 0.40165229902754773
furnace:
  pt:
    mean: 0.0003448756561835742
    seeds: 6
    std: 1.4291545713369087e-05
    threshold: 0.00043109457022946773
