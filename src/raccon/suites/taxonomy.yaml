# Every operation, frequency, bias kind and mechanism of the taxonomy (paper Table I), with the
# bias time t counted from start_s. Positive bias = collision attack, negative = efficiency.
description: taxonomy coverage campaign
attacks:
  - {name: disc-coll-const-falsif, operation: mutation, frequency: discrete, bias: {kind: constant, b: 3.0}, start_s: 60, period_s: 5, mechanism: falsification}
  - {name: clus-coll-const-mitm, operation: mutation, frequency: cluster, bias: {kind: constant, b: 1.5}, start_s: 60, period_s: 60, duration_s: 10, mechanism: mitm}
  - {name: cont-coll-const-falsif, operation: mutation, frequency: continuous, bias: {kind: constant, b: 0.8}, start_s: 60, mechanism: falsification}
  - {name: cont-eff-const-mitm, operation: mutation, frequency: continuous, bias: {kind: constant, b: -0.8}, start_s: 60, mechanism: mitm}
  - {name: clus-eff-linear-mitm, operation: mutation, frequency: cluster, bias: {kind: linear, b: -0.05}, start_s: 60, period_s: 120, duration_s: 30, mechanism: mitm}
  - {name: cont-coll-linear-falsif, operation: mutation, frequency: continuous, bias: {kind: linear, b: 0.01}, start_s: 60, mechanism: falsification}
  - {name: cont-inst-sin-mitm, operation: mutation, frequency: continuous, bias: {kind: sinusoidal, b: 1.0, f: 0.5}, start_s: 60, mechanism: mitm}
  - {name: clus-inst-random-mitm, operation: mutation, frequency: cluster, bias: {kind: random, low: -2.0, high: 2.0}, start_s: 60, period_s: 60, duration_s: 20, mechanism: mitm}
  - {name: disc-inst-random-falsif, operation: mutation, frequency: discrete, bias: {kind: random, low: -3.0, high: 3.0}, start_s: 60, period_s: 2, mechanism: falsification}
  - {name: clus-coll-sin-falsif, operation: mutation, frequency: cluster, bias: {kind: sinusoidal, b: 2.0, f: 0.3}, start_s: 60, period_s: 90, duration_s: 30, end_s: 600, mechanism: falsification}
  - {name: cont-coll-const-masq, operation: fabrication, frequency: continuous, bias: {kind: constant, b: 1.0}, start_s: 60, mechanism: masquerade}
  - {name: clus-eff-const-masq, operation: mutation, frequency: cluster, bias: {kind: constant, b: -1.5}, start_s: 60, period_s: 60, duration_s: 15, mechanism: {kind: masquerade, seq_jump: 5}}
  - {name: disc-coll-const-mitm-fab, operation: fabrication, frequency: discrete, bias: {kind: constant, b: 3.0}, start_s: 60, period_s: 10, mechanism: mitm}
  - {name: clus-replay, operation: fabrication, frequency: cluster, start_s: 60, period_s: 60, duration_s: 15, mechanism: {kind: replay, delay_s: 5.0}}
  - {name: cont-replay, operation: fabrication, frequency: continuous, start_s: 60, mechanism: {kind: replay, delay_s: 2.0}}
  - {name: disc-replay, operation: fabrication, frequency: discrete, start_s: 60, period_s: 3, mechanism: {kind: replay, delay_s: 10.0}}
  - {name: clus-jamming, operation: delivery_prevention, frequency: cluster, start_s: 60, period_s: 20, duration_s: 2, mechanism: jamming}
  - {name: disc-jamming, operation: delivery_prevention, frequency: discrete, start_s: 60, period_s: 1, mechanism: jamming}
  - {name: clus-misdirection, operation: delivery_prevention, frequency: cluster, start_s: 60, period_s: 30, duration_s: 5, mechanism: misdirection}
  - {name: clus-flooding-dp, operation: delivery_prevention, frequency: cluster, start_s: 60, period_s: 10, duration_s: 2, mechanism: {kind: flooding, burst_rate_hz: 5000}}
  - {name: cont-flooding-fab, operation: fabrication, frequency: continuous, bias: {kind: constant, b: 1.2}, start_s: 60, mechanism: {kind: flooding, burst_rate_hz: 2000}}
  - {name: disc-flooding-dp, operation: delivery_prevention, frequency: discrete, start_s: 60, period_s: 4, mechanism: {kind: flooding, burst_rate_hz: 20000}}
  - {name: cont-eff-speed-mitm, operation: mutation, frequency: continuous, field: speed, bias: {kind: constant, b: -1.0}, start_s: 60, mechanism: mitm}
  - {name: cont-hide-braking-floor, operation: mutation, frequency: continuous, bias: {kind: floor, b: 0.0}, start_s: 60, mechanism: mitm}
  - {name: clus-scale-exaggerate, operation: mutation, frequency: cluster, bias: {kind: scale, b: 3.0}, start_s: 60, period_s: 60, duration_s: 20, mechanism: falsification}
  - {name: cont-drift-piecewise, operation: fabrication, frequency: continuous, bias: {kind: piecewise, knots: [[0, 0], [30, 0.5], [60, 1.0], [90, 2.5]]}, start_s: 60, mechanism: masquerade}
