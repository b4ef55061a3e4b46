"""The live view over the wire: the simulated graph (``validation graph --sim``) and
``live_view`` run in processes of their own; this test is a Foxglove client (the
``foxglove.sdk.v1`` subprotocol, the current name of the Foxglove WebSocket protocol,
over a real WebSocket) and must receive the
calibration guidance, live angles, the skeleton's transforms and its stick figure."""
import json
import math
import os
import signal
import struct
import subprocess
import sys
import time

import pytest
from websockets.sync.client import connect

from marcha_common import contract


def _env():
    env = dict(os.environ)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    return env


def _stop(proc):
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        return proc.communicate(timeout=20)[0]
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.communicate()[0]


def _port(view, deadline):
    """The port live_view logged (it binds port 0: any free one)."""
    line = ""
    while time.monotonic() < deadline:
        line = view.stdout.readline()
        if "live view on ws://" in line:
            return int(line.rsplit(":", 1)[1])
        if not line and view.poll() is not None:
            break
    raise AssertionError(f"live_view did not start: {line}")


WANTED = ("/joint_angles", "/tf", "/skeleton", "/calibration/status", "/robot_description", "/tf_static")


def _receive(ws, deadline):
    got = {t: [] for t in WANTED}
    subs = {}
    while time.monotonic() < deadline:
        try:
            frame = ws.recv(timeout=1.0)
        except TimeoutError:
            continue
        if isinstance(frame, str):
            msg = json.loads(frame)
            if msg.get("op") == "advertise":
                new = [c for c in msg["channels"] if c["topic"] in WANTED]
                for c in new:
                    assert c["encoding"] == "json"
                    subs[len(subs) + 1] = c["topic"]
                ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                    {"id": i, "channelId": c["id"]}
                    for i, c in zip(range(len(subs) - len(new) + 1, len(subs) + 1), new)]}))
            continue
        assert frame[0] == 1  # MessageData: opcode, subscription id, log time, payload
        sub_id, _ = struct.unpack_from("<IQ", frame, 1)
        got[subs[sub_id]].append(json.loads(frame[13:]))
        valid = [m for m in got["/joint_angles"] if m["degrees"].get("knee_flexion_r") is not None]
        if len(valid) >= 20 and got["/calibration/status"] and got["/tf_static"] and got["/robot_description"]:
            break
    return got


@pytest.mark.timeout(240)
def test_live_view_serves_angles_skeleton_and_guidance_while_the_rig_runs():
    graph = subprocess.Popen(
        [sys.executable, "-m", "validation.graph", "--sim", "--walk", "25", "--seed", "4", "--rate", "50",
         "--channel", f"live-view-{os.getpid()}"],
        env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    view = subprocess.Popen([sys.executable, "-m", "marcha_description.live_view", "--ros-args", "-p", "port:=0"],
                            env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        port = _port(view, time.monotonic() + 60)
        with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"]) as ws:
            assert ws.subprotocol == "foxglove.sdk.v1"
            assert json.loads(ws.recv(timeout=10))["op"] == "serverInfo"
            got = _receive(ws, time.monotonic() + 150)
    finally:
        view_out, graph_out = _stop(view), _stop(graph)
    context = f"live_view:\n{view_out[-2000:]}\ngraph:\n{graph_out[-3000:]}"
    assert got["/calibration/status"] and all(isinstance(m["data"], str) for m in got["/calibration/status"]), context
    assert "<robot" in got["/robot_description"][-1]["data"]
    valid = [m for m in got["/joint_angles"] if m["degrees"].get("knee_flexion_r") is not None]
    assert len(valid) >= 20, context
    assert valid[-1]["name"] == list(contract.joint_names("r"))
    stamps = [m["header"]["stamp"]["sec"] + m["header"]["stamp"]["nsec"] * 1e-9 for m in valid]
    assert stamps == sorted(stamps) and stamps[-1] > stamps[0]
    # The transforms of a valid instant: the pelvis in world and the whole right leg, with
    # the knee's rotation being its published flexion about +y.
    # Instants with every angle valid (a NaN one leaves its joint's transform out).
    by_stamp = {json.dumps(m["header"]["stamp"], sort_keys=True): m for m in valid if None not in m["position"]}
    assert all(m["transforms"] for m in got["/tf"])
    pairs = [(m, by_stamp.get(json.dumps(m["transforms"][0]["timestamp"], sort_keys=True))) for m in got["/tf"]]
    pairs = [(tf, js) for tf, js in pairs if js is not None]
    assert len(pairs) >= 10, context
    for tf, js in pairs:
        frames = {t["child_frame_id"]: t for t in tf["transforms"]}
        assert {"pelvis", "hip_r_flexion_link", "hip_r_adduction_link", "thigh_r", "shank_r", "foot_r"} == set(frames)
        assert frames["pelvis"]["parent_frame_id"] == "world"
        q = frames["shank_r"]["rotation"]
        knee = js["position"][js["name"].index("knee_flexion_r")]
        assert 2 * math.atan2(q["y"], q["w"]) == pytest.approx(knee, abs=1e-9)
    static = {t["child_frame_id"] for t in got["/tf_static"][-1]["transforms"]}
    assert static == {contract.imu_frame(s) for s in contract.RIGHT_LEG_SEGMENTS}
    # The stick figure: pelvis-hip, thigh, shank, foot triangle of the right leg, in world.
    full = [m for m in got["/skeleton"] if any(len(ln["points"]) == 12 for ln in m["entities"][0]["lines"])]
    assert len(full) >= 10, [len(ln["points"]) for m in got["/skeleton"][-5:] for ln in m["entities"][0]["lines"]]
    assert full[-1]["entities"][0]["frame_id"] == "world"
