# wormd on the real robot: six segments of Futaba RS601CR servos on one RS485 line.
#
# Validated at start (`wormd --config /etc/wormd/wormd.yaml`): an unknown key, a wrong type or a
# value out of range stops the daemon with one line naming the key. A key left out takes its
# default; deploy/wormd-sim.yaml lists every key with its default and what it means.

robot:
  segments: 6
  # Per segment, tail (segment 0) first, its servos: near A, near C, far A, far C.
  # These are the defaults (segment k: 4k+1..4k+4), spelled out so that a re-flashed servo ID is
  # changed here, in one place.
  servo_ids:
    - [1, 2, 3, 4]  # tail
    - [5, 6, 7, 8]
    - [9, 10, 11, 12]
    - [13, 14, 15, 16]
    - [17, 18, 19, 20]
    - [21, 22, 23, 24]  # head
  # Default sign per position: A joints turn +theta/2, C joints -theta/2, mirrored on the far side.
  signs: [1, -1, -1, 1]
  # Per servo ID: goal position = sign * theta / 2 + offset_deg, so offset_deg is the servo
  # position at which its segment's links are straight (theta = 0). Do not type them in:
  # `wormctl calibrate zero` measures every servo's offset and sign into the profile
  # (<state_dir>/profile.yaml), which overrides these. They are used only on a robot without a
  # profile (0.0: none). `sign: -1` here marks a servo mounted the other way round.
  calibration:
    1: {offset_deg: 0.0}
    2: {offset_deg: 0.0}
    3: {offset_deg: 0.0}
    4: {offset_deg: 0.0}
    5: {offset_deg: 0.0}
    6: {offset_deg: 0.0}
    7: {offset_deg: 0.0}
    8: {offset_deg: 0.0}
    9: {offset_deg: 0.0}
    10: {offset_deg: 0.0}
    11: {offset_deg: 0.0}
    12: {offset_deg: 0.0}
    13: {offset_deg: 0.0}
    14: {offset_deg: 0.0}
    15: {offset_deg: 0.0}
    16: {offset_deg: 0.0}
    17: {offset_deg: 0.0}
    18: {offset_deg: 0.0}
    19: {offset_deg: 0.0}
    20: {offset_deg: 0.0}
    21: {offset_deg: 0.0}
    22: {offset_deg: 0.0}
    23: {offset_deg: 0.0}
    24: {offset_deg: 0.0}
  geometry:
    link_length_mm: 50.0
    axis_offset_mm: 95.0
    joint_length_mm: 30.0
    min_angle_deg: 0.0
    max_angle_deg: 110.0

bus:
  port: /dev/wormd-rs485        # udev symlink to the USB-RS485 adapter (udev rule in deploy/)
  baud: 115200                  # must match the servos' baud rate register
  # The adapter switches the line's direction itself (automatic direction control), so the
  # kernel's RS485 mode stays off; set true only for an adapter whose driver needs TIOCSRS485.
  rs485: false
  low_latency: true             # ASYNC_LOW_LATENCY: no 16 ms FTDI latency timer per reply
  echo: false                   # true for a one-wire adapter that hears its own transmission
  retries: 2
  timeout_margin_s: 0.005
  # A lost port (adapter unplugged, EIO): the servos hold their last goals, wormd reports it and
  # reopens the port every second. It retries for ever: a restarted wormd could not open the
  # port either, and five failed starts in two minutes stop the unit (StartLimitBurst).
  reconnect_interval_s: 1.0
  lost_exit_s: 0                # > 0: exit status 1 after that long lost (systemd restarts)

loop:
  period_s: null                # computed from the line's wire time (x 1.1, at least 10 ms)
  read_fields: [present_position, present_current]
  full_read_every: 10           # temperature and voltage of one servo every 10th cycle

grip:
  # Used only until `wormctl calibrate press` measures each segment's own (the profile's).
  current_threshold_ma: 250.0   # mean servo current of a segment pressing on the wall
  release_current_ma: 180.0     # below this a gripping segment has let go (hysteresis)
  current_fraction_of_stall: 0.5  # a grip presses to this fraction of the stall current
  search_rate_deg_per_s: 120.0
  confirm_cycles: 2

gait:
  default: two-motion
  step_timeout_s: 2.0
  arrive_tolerance_deg: 2.0

safety:
  on_shutdown: hold             # SIGTERM: keep gripping where it stands (relax: torque off)
  failed_segment: torque_off

socket:
  path: null                    # the daemon's default
  mode: "0660"                  # owner and group (wormctl users) only
  # Roles. The socket's mode (and /run/wormd: 0750, group wormd) decides who may connect; these
  # two groups decide what a connection may send. Both unset: whoever can connect, everything.
  # With operator_group set, only its members (and root, and user wormd) may walk, stop, relax,
  # learn, arm, health and fault; members of observer_group may send status, watch, gaits and
  # estop; anyone else who can connect may send estop only. A group that does not exist stops
  # wormd at start. For example, everyone in group wormd watches and only those also in
  # wormd-operator drive (groupadd wormd-operator; usermod -aG wormd,wormd-operator NAME):
  # operator_group: wormd-operator
  # observer_group: wormd
  # With mode "0666" and RuntimeDirectoryMode=0755 (a drop-in) any local user may estop.

model:
  course:
    wall_width_mm: 250.0        # the pipe or channel the gaits are made for (nominal width)
    grip_friction: 0.5          # retentive portion on the wall: O-ring 0.5, ABS resin 0.3

logging:
  level: info
  format: auto                  # console on a terminal, JSON under systemd
