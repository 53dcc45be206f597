# A real Dobot Nova 2 on LAN1, a front-lateral RealSense D455 and a wrist D405 (colour nodes by
# stable V4L2 path), and a CAN gripper on can0. Replace the by-id paths with yours
# (`ls /dev/v4l/by-id/`), and set the checkpoint and tokenizer directories.
extends: base.yaml

robot:
  id: nova2-lab
  address: 192.168.5.1         # controller LAN1
  firmware: v4.6               # check the controller's version; v4 means before 4.6 (ServoJ t >= 0.02 s)
  payload:
    mass_kg: 0.5               # gripper + fingers; set to your tool's
    center_of_mass_m: [0.0, 0.0, 0.06]

cameras:
  - name: front                # D455, front-lateral
    source: /dev/v4l/by-id/usb-Intel_R__RealSense_TM__Depth_Camera_455_SERIAL-video-index0
    width: 640
    height: 480
    fps: 30
  - name: wrist                # D405 on the wrist
    source: /dev/v4l/by-id/usb-Intel_R__RealSense_TM__Depth_Camera_405_SERIAL-video-index0
    width: 640
    height: 480
    fps: 30

gripper:
  kind: canopen
  can_interface: socketcan     # USB-CAN adapter (deploy/robot-pc brings up can0)
  can_channel: can0
  can_bitrate: 1000000
  node_id: 1

policy:
  features:
    images: {front: front, wrist: wrist}   # observation.images.<key>: camera name
  checkpoint_dir: /opt/nova-uad/checkpoints/pi05-nova2   # your finetuned pi0.5 (local directory)
  tokenizer_dir: /opt/nova-uad/tokenizers/paligemma     # local copy of the PaliGemma tokenizer
  device: cuda
  dtype: bfloat16

safety:
  # First runs on a new arm or task at a quarter of every velocity, acceleration and jerk limit; raise it
  # (up to 1.0) once the policy's motions have been watched at this speed (see the README).
  speed_scale: 0.25
  # No policy or LeRobot tool drives the arm until `nova-uad calibrate tcp` and `calibrate workspace`
  # have set robot.tool_offset and safety.workspace_box_m for this arm (configs/calibration/nova2-lab.yaml).
  require_calibration: true
  table_z_m: 0.0               # the base stands on the table; the elbow, wrist and flange stay 5 cm above it
  feedback_stale_s: 0.024      # 3 feedback periods
  camera_stale_s: 0.2
  inference_stall_s: 1.0
