# relMSE thresholds for ci.yaml: max(mean + max(3.0*std, 0.25*mean), 1.5*max) over 6 seeds (base seed 1000+), regenerate with `make thresholds`
cornell-glossy:
  df-l:
    mean: 0.05872961925302545
    seeds: 6
    std: 0.016128764073833936
    threshold: 0.13431993306662648
  df-l-nc:
    mean: 0.07360461618032306
    seeds: 6
    std: 0.039152070541382436
    threshold: 0.21964368084506772
  df-n:
    mean: 0.06517582394157555
    seeds: 6
    std: 0.025606602332172896
    threshold: 0.1522504393684833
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
  df-l:
    mean: 0.7039256466333564
    seeds: 6
    std: 0.3082129953602963
    threshold: 1.9534869031376854
  df-l-nc:
    mean: 1.1852478598579663
    seeds: 6
    std: 0.5318760236138186
    threshold: 2.850236352795695
  df-n:
    mean: 0.6834393507986086
    seeds: 6
    std: 0.19468065250297462
    threshold: 1.401534299568157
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
  df-l:
    mean: 0.0012755097282184183
    seeds: 6
    std: 0.00013149221923358371
    threshold: 0.002248797326546167
  df-l-nc:
    mean: 0.0012991153468937114
    seeds: 6
    std: 6.942122774654216e-05
    threshold: 0.0021022351132279652
  df-n:
    mean: 0.0013459899256937984
    seeds: 6
    std: 0.0001561716289750034
    threshold: 0.0024428464606365318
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
