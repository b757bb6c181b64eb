# narrower-section: shipped scenario (see sim/scenario.py for the format)
name: narrower-section
seed: 0
segments: 6
duration_s: 30
course:
  wall_width_mm: 250
  friction: 0.5
  narrowings:
  - - 600
    - 1200
    - 230
expect:
  detected_segments: []
