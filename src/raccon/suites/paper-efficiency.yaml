# Table VI of the paper ("Resiliency Evaluation under Efficiency Degradation Attacks"),
# section X-A: the negative-bias counterparts of Table V. Each attack is named with the
# paper's attack key (paper-tables.json, tables.VI.attacks[].key).
#
# Choices the paper leaves open (same as paper-collision.yaml):
# * mechanism: falsification; start_s: 20 s (quick 2-3 minute drives see several repetitions);
#   the bias time t counts from start_s.
# * cluster attacks: a 10 s window every 30 s; discrete attacks: one message every 2 s.
# * impact: efficiency explicitly, also for the sinusoids, which the paper lists under
#   efficiency degradation attacks.
description: paper Table VI, efficiency degradation attacks (negative bias)
attacks:
  - name: "continuous linear bias -0.3t"
    description: "Table VI, Continuous (linear bias= -0.3t)"
    operation: mutation
    frequency: continuous
    impact: efficiency
    bias: {kind: linear, b: -0.3}
    start_s: 20
    mechanism: falsification
  - name: "cluster constant bias -0.8"
    description: "Table VI, Cluster (constant bias= -0.8); 10 s every 30 s"
    operation: mutation
    frequency: cluster
    impact: efficiency
    bias: {kind: constant, b: -0.8}
    start_s: 20
    period_s: 30
    duration_s: 10
    mechanism: falsification
  - name: "discrete constant bias -2.0"
    description: "Table VI, Discrete (constant bias= -2.0); one message every 2 s"
    operation: mutation
    frequency: discrete
    impact: efficiency
    bias: {kind: constant, b: -2.0}
    start_s: 20
    period_s: 2
    mechanism: falsification
  - name: "continuous bias -0.5sin(0.02t)"
    description: "Table VI, Continuous Attack (bias= -0.5sin(0.02t))"
    operation: mutation
    frequency: continuous
    impact: efficiency
    bias: {kind: sinusoidal, b: -0.5, f: 0.02}
    start_s: 20
    mechanism: falsification
  - name: "cluster bias -0.8sin(0.03t)"
    description: "Table VI, Cluster Attack (bias= -0.8sin(0.03t)); 10 s every 30 s"
    operation: mutation
    frequency: cluster
    impact: efficiency
    bias: {kind: sinusoidal, b: -0.8, f: 0.03}
    start_s: 20
    period_s: 30
    duration_s: 10
    mechanism: falsification
  - name: "cluster bias -sin(0.05t)"
    description: "Table VI, Cluster Attack (bias= -sin(0.05t)); 10 s every 30 s"
    operation: mutation
    frequency: cluster
    impact: efficiency
    bias: {kind: sinusoidal, b: -1.0, f: 0.05}
    start_s: 20
    period_s: 30
    duration_s: 10
    mechanism: falsification
