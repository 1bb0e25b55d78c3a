# Table VII of the paper ("Resiliency Evaluation under Random Mutation and Delivery
# Prevention Attacks"), section X-B. Each attack is named with the paper's attack key
# (paper-tables.json, tables.VII.attacks[].key).
#
# Choices the paper leaves open:
# * random mutation: falsification adding U[-2, 2] to each tampered message; start_s 20 s;
#   cluster: a 10 s window every 30 s; discrete: one message every 2 s (as in Tables V, VI).
# * "intermittent" delivery prevention = cluster jamming: "frequency" is the outage rate
#   (period_s = 1 / frequency) and "duration" the outage length (duration_s).
# * "frequency 0.2hz, duration 5s" is printed in the paper, but a 5 s outage every 5 s leaves
#   no communication at all, and the spec requires duration_s < period_s. We use 4.9 s: the
#   channel is up for one 0.1 s V2V period (about one message) every 5 s.
description: paper Table VII, random mutation and delivery prevention attacks
attacks:
  - name: "continuous random bias {-2.0,2.0}"
    description: "Table VII, Continuous (random bias={-2.0,2.0})"
    operation: mutation
    frequency: continuous
    impact: instability
    bias: {kind: random, low: -2.0, high: 2.0}
    start_s: 20
    mechanism: falsification
  - name: "cluster random bias {-2.0,2.0}"
    description: "Table VII, Cluster (random bias={-2.0,2.0}); 10 s every 30 s"
    operation: mutation
    frequency: cluster
    impact: instability
    bias: {kind: random, low: -2.0, high: 2.0}
    start_s: 20
    period_s: 30
    duration_s: 10
    mechanism: falsification
  - name: "discrete random bias {-2.0,2.0}"
    description: "Table VII, Discrete (random bias={-2.0,2.0}); one message every 2 s"
    operation: mutation
    frequency: discrete
    impact: instability
    bias: {kind: random, low: -2.0, high: 2.0}
    start_s: 20
    period_s: 2
    mechanism: falsification
  - name: "intermittent frequency 0.2hz, duration 1.5s"
    description: "Table VII, Intermittent (frequency= 0.2Hz, duration=1.5s): jammed 1.5 s every 5 s"
    operation: delivery_prevention
    frequency: cluster
    impact: instability
    start_s: 20
    period_s: 5
    duration_s: 1.5
    mechanism: jamming
  - name: "intermittent frequency 0.1hz, duration 2s"
    description: "Table VII, Intermittent (frequency= 0.1Hz, duration=2s): jammed 2 s every 10 s"
    operation: delivery_prevention
    frequency: cluster
    impact: instability
    start_s: 20
    period_s: 10
    duration_s: 2
    mechanism: jamming
  - name: "intermittent frequency 0.2hz, duration 5s"
    description: >-
      Table VII, Intermittent (frequency= 0.2Hz, duration=5s): jammed 4.9 s every 5 s
      (the printed 5 s outage every 5 s would leave no communication; duration must be < period)
    operation: delivery_prevention
    frequency: cluster
    impact: instability
    start_s: 20
    period_s: 5
    duration_s: 4.9
    mechanism: jamming
