# healthy-10000-cycles: shipped scenario (see sim/scenario.py for the format)
name: healthy-10000-cycles
seed: 0
segments: 6
duration_s: 660
faults:
- kind: noisy_current
  segment: 0
  sigma_ma: 30.0
  at_s: 0.0
- kind: noisy_current
  segment: 1
  sigma_ma: 30.0
  at_s: 0.0
- kind: noisy_current
  segment: 2
  sigma_ma: 30.0
  at_s: 0.0
- kind: noisy_current
  segment: 3
  sigma_ma: 30.0
  at_s: 0.0
- kind: noisy_current
  segment: 4
  sigma_ma: 30.0
  at_s: 0.0
- kind: noisy_current
  segment: 5
  sigma_ma: 30.0
  at_s: 0.0
expect:
  detected_segments: []
