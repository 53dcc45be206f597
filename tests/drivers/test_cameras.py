import os
import time

import numpy as np
import pytest

from app.control.kinematics import Nova2Kinematics
from drivers.cameras.discovery import colour_cameras, discover
from drivers.cameras.stream import CameraStalled, CameraStream
from drivers.mock.cameras import SyntheticCamera, SyntheticCameraConfig

NODES = {
    # D455: depth, depth metadata, colour, colour metadata; D405 colour; a plain UVC webcam
    "video0": ("Intel(R) RealSense(TM) Depth Camera 455  Depth", 0),
    "video1": ("Intel(R) RealSense(TM) Depth Camera 455  Depth", 1),
    "video2": ("Intel(R) RealSense(TM) Depth Camera 455  RGB", 0),
    "video3": ("Intel(R) RealSense(TM) Depth Camera 455  RGB", 1),
    "video4": ("Intel(R) RealSense(TM) Depth Camera 405  RGB", 0),
    "video10": ("HD Pro Webcam C920", 0),
}
BY_ID = {
    "usb-Intel_R__RealSense_TM__Depth_Camera_455_AB12-video-index0": "video2",
    "usb-Intel_R__RealSense_TM__Depth_Camera_405_CD34-video-index0": "video4",
}


def fake_tree(root, nodes=NODES, by_id=BY_ID):
    sysfs, dev, ids = root / "sys", root / "dev", root / "by-id"
    for d in (sysfs, dev, ids):
        d.mkdir(parents=True, exist_ok=True)
    for node, (name, index) in nodes.items():
        (sysfs / node).mkdir()
        (sysfs / node / "name").write_text(name + "\n")
        (sysfs / node / "index").write_text(f"{index}\n")
        (dev / node).touch()
    for link, node in by_id.items():
        os.symlink(dev / node, ids / link)
    return sysfs, ids, dev


def test_finds_realsense_colour_nodes_and_uvc_cameras(tmp_path):
    sysfs, ids, dev = fake_tree(tmp_path)
    cams = colour_cameras(discover(sysfs, ids, dev))
    assert [(c.node.rsplit("/", 1)[1], c.realsense_model) for c in cams] == [
        ("video2", "D455"),
        ("video4", "D405"),
        ("video10", None),
    ]
    assert cams[0].stable_path.endswith("Depth_Camera_455_AB12-video-index0")


def test_stable_paths_survive_renumbering(tmp_path):
    first = colour_cameras(discover(*fake_tree(tmp_path / "a")))
    renumbered = {f"video{int(k[5:]) + 7}": v for k, v in NODES.items()}
    by_id = {link: f"video{int(node[5:]) + 7}" for link, node in BY_ID.items()}
    second = colour_cameras(discover(*fake_tree(tmp_path / "b", renumbered, by_id)))
    assert [c.node for c in first] != [c.node for c in second]
    strip = [os.path.basename(c.stable_path) for c in first if c.by_id]
    assert strip == [os.path.basename(c.stable_path) for c in second if c.by_id]


def test_synthetic_frames_change_when_the_arm_moves():
    kin = Nova2Kinematics()
    q = np.array([0.0, 0.0, -np.pi / 2, 0.0, np.pi / 2, 0.0])
    for view in ("front", "wrist"):
        cam = SyntheticCamera(SyntheticCameraConfig(fps=30, width=96, height=96, view=view), lambda: q, kin)
        a = cam.read().copy()
        q_moved = q + [0.4, 0.3, 0.2, 0.0, 0.3, 0.0]
        cam.joints_source = lambda moved=q_moved: moved
        b = cam.read()
        assert a.shape == (96, 96, 3) and a.dtype == np.uint8
        assert np.abs(a.astype(int) - b.astype(int)).sum() > 1000, view


def test_camera_stream_detects_a_stalled_camera():
    kin = Nova2Kinematics()
    cam = SyntheticCamera(SyntheticCameraConfig(fps=30, width=32, height=32), lambda: np.zeros(6), kin)
    stream = CameraStream("front", cam, stale_after_s=0.3).start()
    try:
        deadline = time.monotonic() + 3
        while stream.frames < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
        frame, stamp = stream.latest()
        assert frame.shape == (32, 32, 3) and stamp > 0
        cam.stalled = True
        time.sleep(0.6)
        with pytest.raises(CameraStalled, match="no new frame"):
            stream.latest()
    finally:
        stream.stop()
