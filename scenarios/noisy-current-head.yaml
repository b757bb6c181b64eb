# noisy-current-head: shipped scenario (see sim/scenario.py for the format)
name: noisy-current-head
seed: 0
segments: 6
duration_s: 16
faults:
- kind: noisy_current
  segment: 5
  sigma_ma: 40.0
  at_s: 2.0
expect:
  detected_segments: []
