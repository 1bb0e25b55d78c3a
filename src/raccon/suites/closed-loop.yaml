# Attacks that matter in a physical closed loop (beyond the paper's tables): they act on what
# the preceding vehicle does (its braking) rather than adding a bias blind to it.
# start_s 20 s so that quick (2-3 minute) drives see them; continuous unless said otherwise.
# * floor b: reported = max(true, b) hides braking harder than b (b = 0: all braking;
#   b = -1: hard braking only). A collision attack timed to the leader's manoeuvres.
# * scale b: reported = b * true. b = 0 hides every manoeuvre; b = 2, 3 exaggerate them
#   (exaggerated braking makes the ego brake too hard: efficiency / instability).
# * growing biases: linear +0.3 t (fast, Table V's rate) and +0.05 t (slow, hard to detect).
# * replay of 3 s old genuine values with fresh sequence numbers: during a braking manoeuvre
#   the ego sees the pre-braking acceleration.
# * masquerade: fabricated messages under the preceding vehicle's id, ahead in sequence
#   number (the genuine ones are then rejected as old), reporting true + 2.0.
# * cluster jamming: 5 s outage every 30 s.
description: closed-loop attacks timed to the preceding vehicle's manoeuvres
attacks:
  - name: "hide braking floor 0.0"
    operation: mutation
    frequency: continuous
    impact: collision
    bias: {kind: floor, b: 0.0}
    start_s: 20
    mechanism: mitm
  - name: "hide hard braking floor -1.0"
    operation: mutation
    frequency: continuous
    impact: collision
    bias: {kind: floor, b: -1.0}
    start_s: 20
    mechanism: mitm
  - name: "hide manoeuvres scale 0"
    operation: mutation
    frequency: continuous
    impact: collision
    bias: {kind: scale, b: 0.0}
    start_s: 20
    mechanism: mitm
  - name: "exaggerate braking scale 2.0"
    operation: mutation
    frequency: continuous
    impact: efficiency
    bias: {kind: scale, b: 2.0}
    start_s: 20
    mechanism: mitm
  - name: "exaggerate braking scale 3.0"
    operation: mutation
    frequency: continuous
    impact: efficiency
    bias: {kind: scale, b: 3.0}
    start_s: 20
    mechanism: mitm
  - name: "growing bias linear +0.3t"
    operation: mutation
    frequency: continuous
    impact: collision
    bias: {kind: linear, b: 0.3}
    start_s: 20
    mechanism: mitm
  - name: "slow growing bias linear +0.05t"
    operation: mutation
    frequency: continuous
    impact: collision
    bias: {kind: linear, b: 0.05}
    start_s: 20
    mechanism: mitm
  - name: "replay 3s old values"
    operation: fabrication
    frequency: continuous
    start_s: 20
    mechanism: {kind: replay, delay_s: 3.0}
  - name: "masquerade constant +2.0"
    operation: fabrication
    frequency: continuous
    impact: collision
    bias: {kind: constant, b: 2.0}
    start_s: 20
    mechanism: masquerade
  - name: "cluster jamming 5s every 30s"
    operation: delivery_prevention
    frequency: cluster
    start_s: 20
    period_s: 30
    duration_s: 5
    mechanism: jamming
