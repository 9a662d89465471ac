# relMSE thresholds for ci.yaml: max(mean + max(3.0*std, 0.25*mean), 1.5*max) over 6 seeds (base seed 1000+), regenerate with `make thresholds`
cornell-glossy:
  ppg:
    mean: 0.042228084875814254
    seeds: 6
    std: 0.004837381927970986
    threshold: 0.07043680602594438
  pt:
    mean: 0.026793734434092827
    seeds: 6
    std: 0.003921560715657611
    threshold: 0.050697787544602343
  vapg:
    mean: 0.04885270006611983
    seeds: 6
    std: 0.01925849439588091
    threshold: 0.12410124145121135
door:
  ppg:
    mean: 0.5328868216257225
    seeds: 6
    std: 0.12066355915893427
    threshold: 1.0012531085430951
  pt:
    mean: 0.2860781582476957
    seeds: 6
    std: 0.03852471348755213
    threshold: 0.5151234379361935
  vapg:
    mean: 0.6866782110752263
    seeds: 6
    std: 0.21264142503831074
    threshold: 1.5057726162981995
furnace:
  ppg:
    mean: 0.0014277740793595974
    seeds: 6
    std: 7.911073761035012e-05
    threshold: 0.0022843399663857004
  pt:
    mean: 0.0003448756607936972
    seeds: 6
    std: 1.4291549834320934e-05
    threshold: 0.0005502381725854581
  vapg:
    mean: 0.0013123848811454524
    seeds: 6
    std: 5.860131861010491e-05
    threshold: 0.0020911938231168046
