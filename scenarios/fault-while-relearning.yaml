# fault-while-relearning: shipped scenario (see sim/scenario.py for the format)
name: fault-while-relearning
seed: 0
segments: 6
duration_s: 20
faults:
- kind: dead
  segment: 2
  at_s: 5.0
- kind: dead
  segment: 4
  at_s: 6.0
expect:
  detected_segments:
  - 2
  - 4
