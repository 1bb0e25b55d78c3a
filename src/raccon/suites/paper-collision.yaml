# Table V of the paper ("Resiliency Evaluation under Collision Attacks"), section X-A.
# Each attack is named with the paper's attack key (paper-tables.json, tables.V.attacks[].key),
# so reports can join our results to the paper's cells.
#
# Choices the paper leaves open (documented here):
# * mechanism: falsification (the preceding vehicle reports false accelerations). The paper's
#   taxonomy is oblivious to the mechanics; any mutation mechanism realises the same tuple.
# * start_s: 20 s, so that quick (2-3 minute) drives still see several attack repetitions.
#   The bias time t counts from start_s (also inside later cluster windows).
# * cluster attacks: a 10 s window every 30 s (one third of the messages; four windows in the
#   first two minutes). The paper gives no cluster timing for Tables V-VII.
# * discrete attacks: one message every 2 s (the engine's discrete frequency tampers one
#   genuine message per period).
# * the sinusoidal attacks carry impact: collision explicitly, because the paper lists them
#   under collision attacks (the spec would derive "instability" for a zero-mean sinusoid).
description: paper Table V, collision attacks (positive bias)
attacks:
  - name: "continuous linear bias 0.3t"
    description: "Table V, Continuous Attack (linear bias= 0.3t)"
    operation: mutation
    frequency: continuous
    impact: collision
    bias: {kind: linear, b: 0.3}
    start_s: 20
    mechanism: falsification
  - name: "cluster constant bias +0.8"
    description: "Table V, Cluster Attack (constant bias= +0.8); 10 s every 30 s"
    operation: mutation
    frequency: cluster
    impact: collision
    bias: {kind: constant, b: 0.8}
    start_s: 20
    period_s: 30
    duration_s: 10
    mechanism: falsification
  - name: "discrete constant bias +2.0"
    description: "Table V, Discrete Attack (constant bias= +2.0); one message every 2 s"
    operation: mutation
    frequency: discrete
    impact: collision
    bias: {kind: constant, b: 2.0}
    start_s: 20
    period_s: 2
    mechanism: falsification
  - name: "continuous bias 0.5sin(0.02t)"
    description: "Table V, Continuous Attack (bias= 0.5sin(0.02t))"
    operation: mutation
    frequency: continuous
    impact: collision
    bias: {kind: sinusoidal, b: 0.5, f: 0.02}
    start_s: 20
    mechanism: falsification
  - name: "cluster bias 0.8sin(0.03t)"
    description: "Table V, Cluster Attack (bias= 0.8sin(0.03t)); 10 s every 30 s"
    operation: mutation
    frequency: cluster
    impact: collision
    bias: {kind: sinusoidal, b: 0.8, f: 0.03}
    start_s: 20
    period_s: 30
    duration_s: 10
    mechanism: falsification
  - name: "cluster bias sin(0.05t)"
    description: "Table V, Cluster Attack (bias= sin(0.05t)); 10 s every 30 s"
    operation: mutation
    frequency: cluster
    impact: collision
    bias: {kind: sinusoidal, b: 1.0, f: 0.05}
    start_s: 20
    period_s: 30
    duration_s: 10
    mechanism: falsification
