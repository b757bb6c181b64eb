# refine-narrower-pipe: the pipe is 230 mm where the onboard model says 250 mm; the tail dies at
# 3 s and the robot walks on with five segments, refining the kept gait from measured steps
# (exploring excursions and trials of candidate gaits); it must keep crawling and never switch
# to a gait that measured slower.
name: refine-narrower-pipe
seed: 0
segments: 6
duration_s: 200
course:
  wall_width_mm: 230
  friction: 0.5
faults:
- kind: dead
  segment: 0
  at_s: 3.0
expect:
  detected_segments: [0]
  speed_end_mm_per_s_min: 20
