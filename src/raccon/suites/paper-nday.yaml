# N-day attacks of the paper, section X-C (paper-tables.json, facts.n_day_attacks) and
# Fig. n-day_attacks.
#
# * MITM: continuous sinusoidal bias 0.8 sin(0.05t) on the preceding vehicle's acceleration.
# * DoS through jamming: the channel is jammed for 2 s once every 20 s.
# * DoS through flooding: bursts of fabricated packets once every 10 s for 2 s. Our channel
#   carries 1000 packets/s (V2VConfig.capacity_hz); a burst of 20000 packets/s crowds out
#   about 95 % of the genuine messages (p = 1 - capacity / load).
# * The figure shows a "Flooding Attack with cluster random bias": the spoofed variant sends
#   the burst under the expected sender id with a small random bias U[-0.5, 0.5] (a
#   fabrication), so what gets through is partly fake.
# start_s: 20 s, so quick (2-3 minute) drives see several repetitions.
description: >-
  paper section X-C, N-day attacks (MITM, DoS by jamming, DoS by flooding), and one instance
  of each other mechanism of Table I (masquerade, replay, misdirection)
attacks:
  - name: "mitm continuous bias 0.8sin(0.05t)"
    description: "X-C MITM: continuous sinusoidal bias 0.8 sin(0.05t)"
    operation: mutation
    frequency: continuous
    impact: instability
    bias: {kind: sinusoidal, b: 0.8, f: 0.05}
    start_s: 20
    mechanism: mitm
  - name: "jamming 2s every 20s"
    description: "X-C DoS through jamming: jammed 2 s once every 20 s"
    operation: delivery_prevention
    frequency: cluster
    start_s: 20
    period_s: 20
    duration_s: 2
    mechanism: jamming
  - name: "flooding 2s every 10s"
    description: "X-C DoS through flooding: 2 s bursts once every 10 s, genuine messages crowded out"
    operation: delivery_prevention
    frequency: cluster
    start_s: 20
    period_s: 10
    duration_s: 2
    mechanism: {kind: flooding, burst_rate_hz: 20000}
  - name: "flooding spoofed 2s every 10s, random bias {-0.5,0.5}"
    description: >-
      Fig. n-day_attacks (b): flooding with cluster random bias; the 2 s bursts every 10 s
      carry the expected sender id and accelerations off by U[-0.5, 0.5]
    operation: fabrication
    frequency: cluster
    impact: instability
    bias: {kind: random, low: -0.5, high: 0.5}
    start_s: 20
    period_s: 10
    duration_s: 2
    mechanism: {kind: flooding, burst_rate_hz: 20000, spoof_sender: true}
  # Beyond section X-C: one instance for each remaining mechanism of the paper's Table I
  # (tbl:AttackMech), so the N-day section covers all six well-known mechanisms.
  - name: "masquerade +2.0 for 5s every 30s"
    description: >-
      Table I masquerade: messages under the preceding vehicle's id with its acceleration
      raised by 2 m/s^2 (hides braking), 5 s in every 30 s
    operation: fabrication
    frequency: cluster
    impact: collision
    bias: {kind: constant, b: 2.0}
    start_s: 20
    period_s: 30
    duration_s: 5
    mechanism: masquerade
  - name: "replay 3s-old values for 5s every 30s"
    description: "Table I replay: genuine payloads recorded 3 s earlier re-sent, 5 s in every 30 s"
    operation: fabrication
    frequency: cluster
    start_s: 20
    period_s: 30
    duration_s: 5
    mechanism: {kind: replay, delay_s: 3.0}
  - name: "misdirection 3s every 30s"
    description: "Table I misdirection: messages routed away from the ego, 3 s in every 30 s"
    operation: delivery_prevention
    frequency: cluster
    start_s: 20
    period_s: 30
    duration_s: 3
    mechanism: misdirection
