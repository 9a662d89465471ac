# relMSE thresholds for ci.yaml: mean + max(3.0*std, 0.25*mean) over 6 seeds (base seed 1000+), regenerate with `make thresholds`
cornell-glossy:
  ppg:
    mean: 0.04667384170051525
    seeds: 6
    std: 0.007857221443910503
    threshold: 0.07024550603224676
  pt:
    mean: 0.026793734197423535
    seeds: 6
    std: 0.003921560574185836
    threshold: 0.03855841591998105
door:
  ppg:
    mean: 0.5477378442874271
    seeds: 6
    std: 0.1934175514533257
    threshold: 1.1279904986474043
  pt:
    mean: 0.2860781587820115
    seeds: 6
    std: 0.03852471340734031
    threshold: 0.40165229900403243
furnace:
  ppg:
    mean: 0.0014212581196307577
    seeds: 6
    std: 7.773269242746845e-05
    threshold: 0.001776572649538447
  pt:
    mean: 0.0003448756551628052
    seeds: 6
    std: 1.4291553016566593e-05
    threshold: 0.0004310945689535065
