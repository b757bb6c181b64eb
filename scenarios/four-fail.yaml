# four-fail: shipped scenario (see sim/scenario.py for the format)
name: four-fail
seed: 0
segments: 6
duration_s: 12
faults:
- kind: dead
  segment: 1
  at_s: 5.0
- kind: dead
  segment: 2
  at_s: 6.0
- kind: dead
  segment: 3
  at_s: 7.0
- kind: dead
  segment: 4
  at_s: 8.0
expect:
  immobile: true
