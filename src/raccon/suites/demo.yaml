# A small campaign for the README's demo: one attack of each kind of effect.
description: demo campaign
attacks:
  - {name: ramp-collision, operation: mutation, frequency: continuous, bias: {kind: linear, b: 0.3}, start_s: 30, mechanism: falsification}
  - {name: cluster-bias-1.5, operation: mutation, frequency: cluster, bias: {kind: constant, b: 1.5}, start_s: 30, period_s: 30, duration_s: 10, mechanism: mitm}
  - {name: jamming-2s-every-20s, operation: delivery_prevention, frequency: cluster, start_s: 30, period_s: 20, duration_s: 2, mechanism: jamming}
  - {name: replay-5s, operation: fabrication, frequency: cluster, start_s: 30, period_s: 40, duration_s: 15, mechanism: {kind: replay, delay_s: 5.0}}
  - {name: masquerade-efficiency, operation: fabrication, frequency: continuous, bias: {kind: constant, b: -2.0}, start_s: 30, mechanism: masquerade}
