# The 12 attack instances of the paper's attack impact analysis (section VIII), one per panel
# of its four figures:
#   Fig. continuous_attacks  "Impact of Continuous Attacks": (a) constant bias 0.15,
#                            (b) linear bias -0.005t, (c) sinusoidal bias 0.2sin(0.005t)
#   Fig. cluster_attacks     "Impact of Cluster Attacks": (a) constant bias 0.3,
#                            (b) linear bias -0.02t, (c) sinusoidal bias 0.5sin(0.05t)
#   Fig. discrete_attacks    "Impact of Discrete Attacks": (a) constant bias 0.5,
#                            (b) linear bias -0.005t, (c) sinusoidal bias 5sin(0.005t)
#   Fig. random_attacks      "Impact of Random Bias and Delivery Prevention Attacks":
#                            (a) random continuous bias {-0.2, 0.2},
#                            (b) random clustered bias {-0.8, 0.8}, (c) intermittent communication
# The paper calls them "specifically chosen attack scenarios that result in a perceptible
# impact on the target vehicle, while remaining stealthy" (small deviations or infrequent
# activity). Together they span frequency (continuous / cluster / discrete) x targeted impact
# (collision: positive constant bias; efficiency: negative linear bias; instability:
# zero-mean sinusoid), plus random mutation and delivery prevention.
#
# Choices the paper leaves open (documented here):
# * mechanism: falsification for the mutations, jamming for the intermittent communication.
# * start_s: 20 s, so that quick (2-3 minute) drives see several repetitions; the bias time t
#   counts from start_s (also inside later cluster windows).
# * cluster timing: a 10 s window every 30 s, as in paper-collision/-efficiency/-random-dp
#   (section VIII ends "we will demonstrate the efficacy of RACCON under a similar set of
#   attack instances"). A commented-out sentence of the paper's source mentions cluster attacks
#   "for a duration 2s once every 150s"; a 150 s period would not repeat within a quick run,
#   and the sentence is not part of the published text, so we do not use it.
# * discrete timing: the same commented-out text speaks of "discrete attacks of varying
#   frequencies"; we tamper one message every 1 s, 2 s and 5 s for panels (a), (b), (c).
# * intermittent communication (panel (c) of Fig. random_attacks, no parameters given):
#   jamming 1.5 s every 5 s, the first delivery prevention attack of Table VII.
# * impact is set explicitly: positive constant = collision, negative linear = efficiency,
#   sinusoids, random biases and the outage = instability.
description: paper section VIII, the 12 attack instances of the attack impact analysis
attacks:
  # --- Fig. continuous_attacks
  - name: "continuous constant bias 0.15"
    description: "Sec. VIII, Fig. continuous_attacks (a)"
    operation: mutation
    frequency: continuous
    impact: collision
    bias: {kind: constant, b: 0.15}
    start_s: 20
    mechanism: falsification
  - name: "continuous linear bias -0.005t"
    description: "Sec. VIII, Fig. continuous_attacks (b)"
    operation: mutation
    frequency: continuous
    impact: efficiency
    bias: {kind: linear, b: -0.005}
    start_s: 20
    mechanism: falsification
  - name: "continuous bias 0.2sin(0.005t)"
    description: "Sec. VIII, Fig. continuous_attacks (c)"
    operation: mutation
    frequency: continuous
    impact: instability
    bias: {kind: sinusoidal, b: 0.2, f: 0.005}
    start_s: 20
    mechanism: falsification
  # --- Fig. cluster_attacks (10 s every 30 s)
  - name: "cluster constant bias 0.3"
    description: "Sec. VIII, Fig. cluster_attacks (a); 10 s every 30 s"
    operation: mutation
    frequency: cluster
    impact: collision
    bias: {kind: constant, b: 0.3}
    start_s: 20
    period_s: 30
    duration_s: 10
    mechanism: falsification
  - name: "cluster linear bias -0.02t"
    description: "Sec. VIII, Fig. cluster_attacks (b); 10 s every 30 s"
    operation: mutation
    frequency: cluster
    impact: efficiency
    bias: {kind: linear, b: -0.02}
    start_s: 20
    period_s: 30
    duration_s: 10
    mechanism: falsification
  - name: "cluster bias 0.5sin(0.05t)"
    description: "Sec. VIII, Fig. cluster_attacks (c); 10 s every 30 s"
    operation: mutation
    frequency: cluster
    impact: instability
    bias: {kind: sinusoidal, b: 0.5, f: 0.05}
    start_s: 20
    period_s: 30
    duration_s: 10
    mechanism: falsification
  # --- Fig. discrete_attacks (one message every 1 s, 2 s, 5 s: "varying frequencies")
  - name: "discrete constant bias 0.5"
    description: "Sec. VIII, Fig. discrete_attacks (a); one message every 1 s"
    operation: mutation
    frequency: discrete
    impact: collision
    bias: {kind: constant, b: 0.5}
    start_s: 20
    period_s: 1
    mechanism: falsification
  - name: "discrete linear bias -0.005t"
    description: "Sec. VIII, Fig. discrete_attacks (b); one message every 2 s"
    operation: mutation
    frequency: discrete
    impact: efficiency
    bias: {kind: linear, b: -0.005}
    start_s: 20
    period_s: 2
    mechanism: falsification
  - name: "discrete bias 5sin(0.005t)"
    description: "Sec. VIII, Fig. discrete_attacks (c); one message every 5 s"
    operation: mutation
    frequency: discrete
    impact: instability
    bias: {kind: sinusoidal, b: 5.0, f: 0.005}
    start_s: 20
    period_s: 5
    mechanism: falsification
  # --- Fig. random_attacks
  - name: "continuous random bias {-0.2,0.2}"
    description: "Sec. VIII, Fig. random_attacks (a)"
    operation: mutation
    frequency: continuous
    impact: instability
    bias: {kind: random, low: -0.2, high: 0.2}
    start_s: 20
    mechanism: falsification
  - name: "cluster random bias {-0.8,0.8}"
    description: "Sec. VIII, Fig. random_attacks (b); 10 s every 30 s"
    operation: mutation
    frequency: cluster
    impact: instability
    bias: {kind: random, low: -0.8, high: 0.8}
    start_s: 20
    period_s: 30
    duration_s: 10
    mechanism: falsification
  - name: "intermittent communication 0.2hz, duration 1.5s"
    description: "Sec. VIII, Fig. random_attacks (c); jammed 1.5 s every 5 s"
    operation: delivery_prevention
    frequency: cluster
    impact: instability
    start_s: 20
    period_s: 5
    duration_s: 1.5
    mechanism: jamming
