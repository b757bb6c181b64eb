# noisy-current-middle: shipped scenario (see sim/scenario.py for the format)
name: noisy-current-middle
seed: 0
segments: 6
duration_s: 16
faults:
- kind: noisy_current
  segment: 2
  sigma_ma: 40.0
  at_s: 2.0
expect:
  detected_segments: []
