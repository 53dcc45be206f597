# Everything mocked on loopback: the Dobot controller simulator, a virtual-CAN gripper and
# synthetic cameras. The default config of `make run` and the tests.
extends: base.yaml

robot:
  id: nova2-sim
  address: 127.0.0.1           # the mock; tests pick free ports themselves
  servoj_reply_timeout_s: 0.2  # a loaded 2-core machine delays the mock's replies; real.yaml keeps base's

cameras:
  - {name: front, source: synthetic, width: 224, height: 224, fps: 30}
  - {name: wrist, source: synthetic, width: 224, height: 224, fps: 30}

gripper:
  kind: canopen
  can_interface: virtual       # python-can's in-process virtual bus (no vcan on these kernels)
  can_channel: nova-uad-gripper
  reply_timeout_s: 0.5         # a loaded 2-core machine delays the mock's node; real.yaml keeps base's
  canopen:
    heartbeat_timeout_s: 1.0

policy:
  features:
    images: {front: front, wrist: wrist}   # observation.images.<key>: camera name
  torch_threads: 1             # leave the second core to feedback and the servo loop

safety:
  feedback_stale_s: 0.2        # a loaded 2-core machine delays packets; the real value is in real.yaml
  camera_stale_s: 2.0
  inference_stall_s: 10.0
