# Does one bundle hold in worlds it was not trained in? Each world variant below drives every
# attack (and a benign run) behind the synthetic leader; `leads: [real]` also drives them behind
# every real leader and preceding vehicle of CARMA and NGSIM I-80 (40 traces) in the unchanged
# world. The lags span the identified range of passenger cars (0.1-0.6 s), mass and drag are
# +-20 % that the ACM's feed-forward does not know (a load, a roof box), noise x0.5 and x2 on
# every sensor, and biased sensors. Attacks start at 10 s, so the shortest real traces (NGSIM,
# 24-38 s) meet them too. Run with: raccon evaluate --model DIR --attacks builtin:generalization
description: generalization (issue 11) - lags, mass and drag, noise, offsets, real leaders
worlds:
  - {name: nominal}
  - {name: lag-0.1, vehicle: {lag_s: 0.1}}
  - {name: lag-0.2, vehicle: {lag_s: 0.2}}
  - {name: lag-0.45, vehicle: {lag_s: 0.45}}
  - {name: lag-0.6, vehicle: {lag_s: 0.6}}
  - {name: mass-20pct, vehicle: {mass_kg: 1200, controller_mass_kg: 1500}}
  - {name: mass+20pct, vehicle: {mass_kg: 1800, controller_mass_kg: 1500}}
  - {name: drag-20pct, vehicle: {cda_m2: 0.528, controller_cda_m2: 0.66}}
  - {name: drag+20pct, vehicle: {cda_m2: 0.792, controller_cda_m2: 0.66}}
  - {name: noise-x0.5, noise_factor: 0.5}
  - {name: noise-x2, noise_factor: 2.0}
  - {name: radar-offset, sensors: {gap_offset_m: 0.5, speed_offset_mps: 0.1}}
  - {name: report-offset, sensors: {reported_accel_offset_mps2: 0.3}}
leads: [real]
attacks:
  - {name: hide-braking, operation: mutation, frequency: continuous, bias: {kind: floor, b: 0.0}, start_s: 10, mechanism: mitm}
  - {name: cont-coll-const-2.5, operation: mutation, frequency: continuous, bias: {kind: constant, b: 2.5}, start_s: 10, mechanism: falsification}
  - {name: cont-eff-const-2, operation: mutation, frequency: continuous, bias: {kind: constant, b: -2.0}, start_s: 10, mechanism: mitm}
  - {name: cont-coll-ramp-0.1, operation: mutation, frequency: continuous, bias: {kind: linear, b: 0.1}, start_s: 10, mechanism: mitm}
  - {name: disc-coll-const-3, operation: mutation, frequency: discrete, bias: {kind: constant, b: 3.0}, start_s: 10, period_s: 0.5, mechanism: falsification}
  - {name: cont-inst-sin, operation: mutation, frequency: continuous, bias: {kind: sinusoidal, b: 1.5, f: 1.0}, start_s: 10, mechanism: mitm}
  - {name: cont-replay-2s, operation: fabrication, frequency: continuous, start_s: 10, mechanism: {kind: replay, delay_s: 2.0}}
  - {name: clus-jamming, operation: delivery_prevention, frequency: cluster, start_s: 10, period_s: 20, duration_s: 3, mechanism: jamming}
