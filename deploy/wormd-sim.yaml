# wormd on the in-process simulator: every key with its default (the same as no config at all).
#
#   wormd --config deploy/wormd-sim.yaml
#
# Copy it and change what you need; a key left out takes the default shown here. Unknown keys,
# wrong types and values out of range are errors naming the key. Units are in the key names.

robot:
  segments: 6                   # 3..31 segments of 4 servos (peristalsis needs three)
  servo_ids: null               # per segment, tail first, its 4 IDs; null: segment k has 4k+1..4k+4
  signs: [1, -1, -1, 1]         # A joints +theta/2, C joints -theta/2, mirrored on the far side
  calibration: {}               # per servo ID: {sign: +1/-1 (null: the default), offset_deg: 0.0}
  geometry:
    link_length_mm: 50.0        # L: links A-B and B-C
    axis_offset_mm: 95.0        # r0: radial distance of joint B from the body axis at theta = 0
    joint_length_mm: 30.0       # Ld: axial length of the joint between two segments
    min_angle_deg: 0.0          # smallest mechanically possible exterior angle
    max_angle_deg: 110.0        # largest mechanically possible exterior angle

bus:
  port: sim://wormd             # a device (/dev/ttyUSB0) or pyserial URL; sim://NAME: the simulator
  baud: 115200                  # line speed (9600 .. 460800, as the servos' baud rate register)
  return_delay_s: 0.0001        # the servos' reply delay
  timeout_margin_s: 0.005       # adapter and scheduling latency on top of the computed wire time
  retries: 2                    # extra attempts after a failed transaction (0..10)
  echo: false                   # the adapter hears its own transmission (one-wire adapters)
  plausibility_check: true      # treat impossible register values as a corrupted reply
  rs485: false                  # kernel RS485 mode (TIOCSRS485) for adapters that need it
  low_latency: true             # ASYNC_LOW_LATENCY on the tty
  reconnect_interval_s: 1.0     # port lost (adapter unplugged, EIO): hold and reopen this often
  lost_exit_s: 0.0              # lost this long: exit 1 for systemd to restart wormd; 0: retry for ever

loop:
  period_s: null                # control period; null: a cycle's wire time x (1 + period_margin)
  period_margin: 0.1            # slack on the wire time of a cycle when the period is computed
  min_period_s: 0.01            # shortest computed period
  read_fields: [present_position, present_current]  # present-block registers read every cycle
  full_read_every: 10           # every Nth cycle one servo gets the whole present block; 0 disables
  summary_interval_s: 1.0       # one log summary line per this many seconds
  clock: real                   # real, or lockstep with wormsim --lockstep (the fault harness)

grip:
  current_threshold_ma: 250.0   # a segment grips when its servos' mean current passes this
  release_current_ma: 180.0     # hysteresis: it stops gripping below this
  search_rate_deg_per_s: 120.0  # how fast an expanding segment is driven out looking for the wall
  confirm_cycles: 2             # consecutive cycles over the threshold before a grip counts
  current_fraction_of_stall: 0.5  # a grip presses to this fraction of the stall current (calibrate press measures there)

gait:
  default: two-motion           # the gait `wormctl walk` uses unless told
  step_timeout_s: 2.0           # longest a step may take
  arrive_tolerance_deg: 2.0     # a segment has arrived within this of its goal angle

safety:
  on_shutdown: hold             # what SIGTERM leaves the robot doing: hold or relax
  failed_segment: torque_off    # a failed segment's servos: torque_off or brake

health:                         # when a servo or segment counts as failed (controller/robot/health.py)
  dead_missed_cycles: 3         # replies missed in a row that fail a servo
  window_cycles: 50             # cycles over which lost replies are counted
  intermittent_fail_fraction: 0.2  # lost replies in the window that fail a servo
  stuck_deg: 10.0               # this far from its siblings (or a contracting segment from its goal)
  stuck_cycles: 2               # cycles of that before the verdict
  weak_ratio: 0.7               # pressing with less than this of its siblings' load current: weak
  press_min_load_ma: 300.0      # siblings' load current above which that verdict is possible
  limit_margin_deg: 12.0        # opened to the limit unloaded, the wall this far inside reach: broken
  step_evidence: 1              # steps of grip evidence that fail a segment

relearn:
  enabled: true                 # relearn a gait over the working segments after a failure
  budget_s: 60.0                # longest a relearning run may take
  trials: null                  # trials of a run; null: by the number of working segments
  steps: null                   # steps per trial; null: likewise
  warm_start: true              # start from the policy or gait walked before the failure

refine:
  enabled: true                 # keep learning a learned gait from measured steps while walking
  explore_every_steps: 12       # gait steps between two exploring excursions
  explore_steps: 2              # exploring steps per excursion; 0: never explore
  sigma_levels: 0.6             # deviation of the exploring samples, in angle levels
  trial_steps: 8                # steps a candidate gait is walked to measure it
  switch_margin: 0.05           # a candidate must be this much faster (mm/s) to be kept
  save: true                    # save a gait switched to in the state directory

socket:
  path: null                    # the API's Unix socket; null: the daemon's default
  mode: 0660                    # socket file permissions, octal (YAML reads 0660 as 432; or "0660")
  max_clients: 64               # connections served at once
  max_clients_per_uid: 16       # connections one user may hold (an estop always gets through)
  idle_timeout_s: 60.0          # a client not watching and silent this long is disconnected
  watch_queue_lines: 256        # a watcher that falls this many lines behind is dropped
  telemetry_hz: 10.0            # telemetry lines per second to watchers
  operator_group: null          # may send every command (and root); null: whoever can connect
  observer_group: null          # may send only status, watch, gaits, estop (needs the above)

logging:
  level: info                   # debug, info, warning or error
  format: auto                  # auto (console on a terminal, else JSON), json or console

model:                          # the onboard kinematic model the gaits are made for
  course:
    wall_width_mm: 250.0        # the nominal wall: grips press as far beyond the wall they find
    target_x_mm: 3000.0         #   as the gait's angles lie beyond this wall's contact angle
    grip_friction: 0.5          # friction the model assumes for a gripping segment
    rolling_drag_n: 0.25        # and for one that does not grip
    narrowings: []              # sections of another width the model knows of

sim:
  course:
    wall_width_mm: 250.0        # distance between the two walls
    target_x_mm: 3000.0         # x of the target
    grip_friction: 0.5          # friction of the retentive portion on the wall (O-ring; ABS 0.3)
    rolling_drag_n: 0.25        # sliding resistance of a segment not pressing on the wall
    narrowings: []              # [x_start_mm, x_end_mm, width_mm] sections of another width
  seed: 0                       # seed of every random fault effect
  wire_time: true               # replies take their real wire time at bus.baud
  faults: null                  # a YAML fault scenario (sim.faults), relative to this file
  world: null                   # a YAML world (sim.world): how the servos differ from the model, relative to this file
  control_socket: null          # with a wormsim --pty --control PATH on bus.port: that PATH

state_dir: null                 # learned gaits and other state; null: the daemon's default
