# nova-uad base config: every key the application reads, with its default.
# Units are SI and named in the key (m, rad, s, Hz). Other configs `extends:` this file and
# override only what differs. Validate with: nova-uad config validate FILE
# A relative path in a config file is relative to that file's directory (here: configs/);
# one given with --set, relative to the current directory.

robot:
  id: nova2                    # names the calibration overlay configs/calibration/<id>.yaml
  address: 127.0.0.1           # controller IP (LAN1 default on a real Nova 2: 192.168.5.1)
  firmware: v4.6               # v3 | v4 (before 4.6: ServoJ t >= 0.02 s) | v4.6 (t >= 0.004 s)
  dashboard_port: 29999        # V4: every command, ServoJ included
  feedback_port: 30004         # real-time feedback, one 1440-byte packet every 8 ms
  motion_port: 30003           # V3 firmware only: motion commands
  connect_timeout_s: 2.0       # TCP connect timeout
  reply_timeout_s: 1.0         # longest wait for a dashboard reply
  servoj_reply_timeout_s: 0.032  # longest wait for a ServoJ's queue-id reply (4 servo periods): later is a fault
  joint_limits_rad:            # [lower, upper] per joint; may be narrower than the URDF, never wider
    - [-6.28, 6.28]
    - [-3.14, 3.14]
    - [-2.79, 2.79]
    - [-6.28, 6.28]
    - [-6.28, 6.28]
    - [-6.28, 6.28]
  max_velocity_rad_s: [1.57, 1.57, 1.57, 1.57, 1.57, 1.57]       # conservative: Dobot's are unverified
  max_acceleration_rad_s2: [4.0, 4.0, 4.0, 4.0, 4.0, 4.0]
  max_jerk_rad_s3: [40.0, 40.0, 40.0, 40.0, 40.0, 40.0]
  servo_period_s: 0.008        # control-loop period, also the ServoJ t sent with every command
  servoj_aheadtime: 50         # ServoJ aheadtime [20, 100], acts like a D gain
  servoj_gain: 500             # ServoJ gain [200, 1000], acts like a P gain
  home_joints_rad: [0.0, 0.0, -1.5707963267948966, 0.0, 1.5707963267948966, 0.0]
  tool_offset:                 # TCP relative to the flange (set by `calibrate tcp` later)
    translation_m: [0.0, 0.0, 0.0]
    rotation_axis_angle_rad: [0.0, 0.0, 0.0]
  payload:                     # sent with EnableRobot(load, cx, cy, cz)
    mass_kg: 0.0
    center_of_mass_m: [0.0, 0.0, 0.0]

cameras: []                    # list of {name, source, width, height, fps}; see sim.yaml / real.yaml

gripper:
  kind: none                   # canopen (a CiA 402 node) | tool_do | none
  can_interface: virtual       # python-can interface: virtual (the mock's node, in-process), socketcan, slcan
  can_channel: nova-uad-gripper
  can_bitrate: 1000000         # bit/s
  node_id: 1                   # the gripper's CANopen node id (1..127)
  reply_timeout_s: 0.1         # longest wait for an SDO answer or set-point acknowledge; oldest status PDO accepted
  tool_do_index: 1             # kind tool_do: the tool digital output that closes the gripper
  canopen:                     # kind canopen: CiA 402 profile position mode through the `canopen` library
    eds_file: ../drivers/gripper/generic_cia402_gripper.eds  # your gripper's EDS/DCF (relative: to this file)
    heartbeat_period_s: 0.05   # written to the node's producer heartbeat time 0x1017
    heartbeat_timeout_s: 0.25  # no heartbeat for this long: the gripper worker reports an error
    stroke_raw: null           # [closed, open] raw positions; null: software position limits 0x607D [min, max]
    speed_fraction: 1.0        # of the max profile velocity 0x607F
    force_fraction: 0.5        # grip force, of the rated torque (force_index in per mille)
    force_index: 0x6072        # the force-limit object: CiA 402 max torque, or the vendor's force object
    holding_statusword_bit: 11 # statusword bit set while an object is held (402: internal limit active)

policy:
  checkpoint_dir: ../models/tiny-pi05    # local directory of a saved PI05Policy (never downloaded)
  tokenizer_dir: ../models/tiny-pi05/tokenizer
  device: cpu                  # cpu | cuda | cuda:N
  dtype: float32               # float32 | bfloat16
  torch_threads: 0             # 0 leaves torch's default
  chunk_size: 50               # H: actions per chunk
  executed_actions: 10         # S: actions executed before replanning
  action_rate_hz: 20           # 1 / T_act
  action_representation: ee_chunk_relative  # ee_chunk_relative | joint_chunk_relative | joint_absolute | ee_absolute | ee_incremental
  action_frame: base           # frame of ee_* pose changes: base | tool
  chunk_reference: measured    # chunk-start pose: measured (QActual) | commanded
  remote: null                 # HOST:PORT of a `nova-uad serve` GPU host; null: run the policy here
  features:                    # must match the checkpoint's own config (checked at load)
    images: {}                 # observation.images.<key>: camera name (sim.yaml / real.yaml set them)
    state:                     # observation.state, in order
      - {name: tool_position, size: 3, unit: m}
      - {name: tool_rotation, size: 3, unit: axis_angle_rad}
      - {name: gripper, size: 1, unit: fraction}
    action_dim: 7
    action_layout:             # indices into the action vector
      translation: [0, 1, 2]
      rotation: [3, 4, 5]      # axis-angle
      joints: []
      gripper: [6]

uad:
  mode: uad                    # uad | vanilla | n1 | rtc
  num_steps: 10                # N: denoising steps of the tail (and of vanilla)
  urgent_steps: 1              # K: denoising steps before the urgent actions are released
  num_urgent: auto             # U: urgent actions per chunk, an integer in 1..S-1 or auto (tuned)
  reconcile: true              # Trajectory Reconciliation. Off (UAER alone): the released urgent tokens stay
                               # frozen at t = 0 as context for the tail's remaining steps; the paper does
                               # not specify this case, it is this implementation's choice
  ghost_correction: false      # GAC: only for incremental actions (ee_incremental) with reconcile on

safety:
  workspace_box_m: [[-0.7, -0.7, 0.0], [0.7, 0.7, 1.0]]  # tool position box [[xmin,ymin,zmin],[xmax,ymax,zmax]]
  joint_limit_margin_rad: 0.05 # commands stay this far inside the joint limits
  max_tool_speed_m_s: 0.5
  tool_speed_planning_margin: 0.9  # the streamer plans every segment at or below this fraction of the tool-speed limit
  feedback_stale_s: 0.024      # no valid feedback packet for this long: controlled stop (3 periods)
  inference_stall_s: 2.0       # a chunk not done in this long: controlled stop
  camera_stale_s: 0.5          # a camera without a new frame for this long: controlled stop
  max_queue_lag: 8             # ServoJ queue ids ahead of CurrentCommandId before stopping
  max_tracking_error_rad: 0.1  # measured joints this far from the last ServoJ sent (at rest): Stop() where it is
  tracking_lag_s: 0.01         # plus this times each joint's commanded speed, capped at 0.2 rad (bringup measures it)

controller:                    # the servo loop's own process (owns the arm's connections while it moves)
  realtime_priority: 80        # SCHED_FIFO priority to ask for (1-99; 0: none); refused -> runs without, says so
  cpu: null                    # pin the controller process to this CPU (e.g. one isolated with isolcpus); null: any
  max_consecutive_overruns: 3  # more late ticks in a row (later than 1.5 servo periods) is a fault: controlled stop
  stall_periods: 6             # silent this many servo periods while moving = hung (above the overrun tolerance);
                               # a controller that dies is seen at once
  max_chunk_age_s: 1.0         # a policy chunk whose observation is older when it would start is refused: stop
  max_gap_s: 0.1               # a longer gap between two servo ticks (a stall, a stopped process, a suspend):
                               # Stop() where the arm is; a shorter one over 1.5 periods re-bases on the arm's state

remote:                        # remote inference: `nova-uad serve` on a GPU host, policy.remote on the robot PC
  bind: 127.0.0.1:50051        # the server's interface:port (loopback by default; a LAN address to serve a robot PC)
  token_env: NOVA_UAD_TOKEN    # env var with the shared token both sides must hold; unset: no token required
  tls_cert: null               # server: certificate file (with tls_key); client: the certificate to trust
  tls_key: null
  max_message_bytes: 8388608   # larger observations are refused
  heartbeat_period_s: 0.5      # the robot PC pings this often
  link_timeout_s: 2.0          # no answer for this long: the link is lost, the arm stops
  session_timeout_s: 5.0       # a robot session silent this long is closed and another may connect
  jpeg_quality: 90             # camera frames travel JPEG-encoded

logging:
  run_dir: null                # episode records and Rerun recordings go under here; null: runs/ in the current directory
  rerun: true                  # write one .rrd per episode
  camera_rate_hz: 10           # camera frames in the recording: each camera's newest frame, at most this often
