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
description: paper section X-C, N-day attacks (MITM, DoS by jamming, DoS by flooding)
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
