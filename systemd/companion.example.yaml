# The companion service's configuration (companion run --config /etc/companion/companion.yaml).
# Every key is shown with its default; only `area.origin_lat_deg` and `area.origin_lon_deg` are required.
# Check a file with:  companion check-config /etc/companion/companion.yaml   (exit 2 + one line on an error)
# Times are seconds, distances metres, altitudes above home.

link:                             # the MAVLink connection to the autopilot
  connection: /dev/ttyAMA0:921600 # serial DEVICE:BAUD or DEVICE,BAUD (DEVICE an absolute path), or udpin:HOST:PORT /
                                  # udpout:HOST:PORT / udp:HOST:PORT / tcp:HOST:PORT / tcpin:HOST:PORT, PORT 1-65535
                                  # (e.g. udpin:0.0.0.0:14540 behind mavlink-router); anything else is an error
  system_id: null                 # null = the vehicle's own system id (what an onboard computer should use)
  component_id: 191               # MAV_COMP_ID_ONBOARD_COMPUTER
  vehicle_system_id: null         # the vehicle to fly; null = the only autopilot heard (with two heard, the companion
                                  # names both in a STATUSTEXT and waits for this key); other systems are ignored
  gcs_system_ids: []              # ground stations whose MAV_CMD_USER_1 hands over; [] = any MAV_TYPE_GCS heartbeat
  heartbeat_timeout_s: 3.0        # commands need an autopilot HEARTBEAT at most this old; silence this long = link lost
  position_rate_hz: 10.0          # requested GLOBAL_POSITION_INT rate (rates are requested again after each reconnect)
  reconnect_interval_s: 1.0       # pause between attempts to reopen a broken serial port / TCP connection
  mission_timeout_s: 1.5          # mission protocol: resend after this long without an answer
  mission_retries: 5              # mission protocol: resends / restarts before a transfer fails
  command_timeout_s: 1.5          # COMMAND_LONG: resend after this long without COMMAND_ACK
  command_retries: 3              # COMMAND_LONG: resends before a command fails
  signing_key_file: null          # MAVLink 2 signing: a file with 64 hex digits or a passphrase (SHA-256, as MAVProxy);
                                  # when set, outgoing messages are signed and unsigned incoming commands are ignored
  tlog: true                      # record all traffic, both directions, as traffic.tlog next to the mission log

area:                             # the map: its south-west corner, its grid, limits
  origin_lat_deg: 47.397742       # REQUIRED: latitude of the map's south-west corner
  origin_lon_deg: 8.545594        # REQUIRED: longitude of the map's south-west corner
  rotation_deg: 0.0               # the map's x axis, degrees counter-clockwise from east
  rows: 15                        # cells along north
  cols: 15                        # cells along east
  resolution_m: 2.5               # cell side (this grid: a 37.5 m square)
  min_altitude_m: 5.0             # no waypoint lower than this
  max_altitude_m: 30.0            # no waypoint higher than this
  geofence: []                    # optional polygon [[lat, lon], [lat, lon], [lat, lon], ...] every waypoint stays inside

problem:                          # the planning problem (the grid comes from `area`, the start from the vehicle)
  budget_s: 150.0                 # effective mission time: flight, measurements and waiting for plans
  altitudes_m: [8.0, 14.0]        # measurement altitudes of the action lattice (inside the area's altitude limits)
  radius_m: 11.0                  # next measurement within this distance of the vehicle
  roi_threshold: 0.4              # regions of interest: mean + beta * variance >= threshold
  roi_beta: 0.0
  reward_cost_offset_s: 1.0       # c0 in the planner's reward gain / (cost + c0)
  camera:                         # the sensor model (must match the real camera)
    fov_deg: 60.0                 # full field of view of the square image
    noise_a: 0.05                 # measurement noise variance a (1 - exp(-b h))
    noise_b: 0.2
    coarse_altitude_m: 10.0       # above this the camera resolves coarse_factor x coarse_factor blocks of cells
    coarse_factor: 2
  gp:                             # the prior map (Matern-3/2 Gaussian process)
    variance: 1.82
    lengthscale_m: 3.67
    mean: 0.5
    fit: null                     # refit variance and lengthscale_m by ML-II from the mission's images; e.g.
                                  # {after_images: 10, every_images: 10, variance_bounds: [0.001, 1.0],
                                  #  lengthscale_bounds_m: null (one cell to twice the map side), restarts: 1}
  flight:                         # the vehicle's speed profile; with mission.flight_model: vehicle the companion reads
                                  # the acceleration and jerk (WP_ACC/WP_JERK, MPC_ACC_HOR/MPC_JERK_AUTO) from the vehicle
    acceleration_m_s2: 2.0
    max_speed_m_s: 2.0            # the speed the missions set (mission.set_speed)
    measurement_time_s: 0.0       # extra time charged per image (capture, settling)
    jerk_m_s3: null               # jerk limit: S-curve legs; null = trapezoids
    overhead_s: 0.0               # fixed time every leg takes beyond its profile (seconds; may be negative)
    overhead_s_per_m: 0.0         # and per metre of leg (s/m, above -1/max_speed_m_s)

planner:
  name: auto                      # auto = the learned planner (alphazero) when installed and its model fits, else greedy;
                                  # or random, lawnmower, greedy, cmaes, mcts, alphazero
  settings: null                  # the planner's own keys, e.g. {simulations: 16} for alphazero; null = its defaults
  seed: 0                         # planner random seed
  isolation: process              # process (default: planning never slows the MAVLink loop) or thread
  queue_depth: 1                  # waypoints queued beyond the one being flown to (ArduPilot needs and gets >= 3)

mission:
  end_action: RTL                 # RTL, LAND or LOITER: the last item of every mission and the command at budget end
  hold_s: 10.0                    # loiter this long at the last queued waypoint before the end action (0: no hold)
  keep_hold: true                 # ArduPilot: while the companion is active with more to send, it restarts the hold
                                  # (so it runs out only when the companion is gone, not when an upload is slow)
  resume_after_end_action: false  # true: an ArduPilot vehicle that began its RTL item (hold over) is sent back to work
  reserve_s: 0.0                  # seconds of budget_s kept back from planning
  takeoff: true                   # missions uploaded on the ground start with NAV_TAKEOFF (needed to start AUTO there)
  set_speed: true                 # DO_CHANGE_SPEED to problem.flight.max_speed_m_s before the first waypoint, so the
                                  # vehicle flies at the speed the planner costs (off: problem.flight must match it)
  flight_model: vehicle           # vehicle: read the autopilot's acceleration/jerk limits (and its speed without
                                  # set_speed) before the hand-over and plan with them; configured: problem.flight as is
  learn_leg_time: true            # plan with the leg-time correction learnt in flight (flown - profile = c0 + c1 d)
  acceptance_radius_m: 1.0        # each waypoint's acceptance radius (PX4 uses it, default NAV_ACC_RAD 2 m; ArduCopter
                                  # ignores it and keeps whole metres); the camera fires this close to the position
  max_pose_error_m: 5.0           # an image taken further than this from its waypoint (GPS glitch) is not fused
  end_timeout_s: 5.0              # repeat the end action if neither COMMAND_ACK nor the mode change confirms it

handover:                         # the companion is passive until the operator hands over
  trigger: either                 # auto_mission: armed, airborne, in `mode`, flying the companion's mission;
                                  # user_command: MAV_CMD_USER_1 (param1 = 1) from the GCS while armed and airborne; either
  mode: AUTO                      # the mode of the hand-over; leaving it is a pilot takeover (AUTO = PX4 AUTO.MISSION)
  preflight_upload: true          # upload the first mission while disarmed on the ground, for the operator to start
  airborne_altitude_m: 1.0        # airborne per EXTENDED_SYS_STATE, or (without it) above this height

sensing:                          # a key marked frames: / simulated: only applies to that source; set to other than its
                                  # default with the other source, it is ignored with a warning (check-config, run)
  source: frames                  # frames: images a camera driver writes to frames_dir; simulated: a ground-truth field
  field: null                     # simulated: ground-truth raster (.npy, grayscale .png, GeoTIFF); null = random field
  field_seed: 0                   # simulated: seed of the random field
  noise_seed: 1                   # simulated: seed of the measurement noise
  frames_dir: /var/lib/companion/frames  # frames: the camera driver's output (IMG_*.json + pixels; docs/companion.md);
                                  # must be an existing, readable directory
  frame_timeout_s: 5.0            # wait this long for a frame after its capture message, or for a late image

log:
  state_dir: /var/lib/companion   # mission logs in <state_dir>/missions/<id>/ (systemd StateDirectory=)
  checkpoint_every: 10            # full map checkpoint every N measurements
  fsync: true                     # fsync the mission log in the background (power-loss safety)
  resume: true                    # on start, continue an unfinished mission of the same map and planner
  statustext_interval_s: 1.0      # at most one replan STATUSTEXT per this many seconds

limits:
  memory_mb: 300.0                # the map's dense covariance (N^2 float64, 4 copies at peak) must fit in this

status:                           # the operator's read-only status page: map and uncertainty, ROI, path, waypoints,
                                  # budget, state (docs/companion.md, "Status page"); null listen = no page
  listen: 127.0.0.1:8080          # HOST:PORT or [IPV6]:PORT; loopback = this computer only (reach it by ssh -L);
                                  # 0.0.0.0:8080 = the vehicle's network, which needs token_file
  token_file: null                # a file with the token (?token=... or Authorization: Bearer ...), read at start;
                                  # required off loopback: missing or empty is a config error before take-off
