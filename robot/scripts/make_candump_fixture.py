#!/usr/bin/env python3
"""Makes robot/tests/fixtures/piper_bus.log (a `candump -L` log) and piper_bus.expected.json.

The frames come from AgileX's piper_sdk 0.6.2 encoder (host commands, through a fake transport
that records them) and from struct-packed feedback laid out as piper_protocol.md describes;
python-can's CanutilsLogWriter writes the log, so neither the framing nor the bytes are produced
by the code under test. A few deliberately bad frames are mixed in. The expectation file lists,
per log line, the message kind the frame must decode to or the decode error it must raise.

Usage: make_candump_fixture.py OUT_DIR   (needs piper-sdk==0.6.2 and python-can)
"""
import json
import os
import struct
import sys

import can
from can.io import CanutilsLogWriter
from piper_sdk import C_PiperInterface_V2, C_STD_CAN


class FakeCan:
    CAN_STATUS = C_STD_CAN.CAN_STATUS

    def __init__(self):
        self.sent = []

    def SendCanMessage(self, arbitration_id, data, dlc=8, is_extended_id=False):
        self.sent.append((arbitration_id, bytes(data)))
        return self.CAN_STATUS.SEND_MESSAGE_SUCCESS


def main():
    out = sys.argv[1]
    piper = C_PiperInterface_V2("fixture", judge_flag=False, can_auto_init=False)
    fake = FakeCan()
    piper._C_PiperInterface_V2__arm_can = fake
    t = [1765650000.0]
    rows = []  # (msg, expectation)

    def emit(cid, data, expect, ext=False, chan="can_left", fields=None):
        t[0] += 0.000250
        m = can.Message(timestamp=t[0], arbitration_id=cid, data=bytes(data), is_extended_id=ext,
                        channel=chan, is_rx=True)
        e = {"expect": expect}
        if fields:
            e["fields"] = fields
        rows.append((m, e))

    def tx(kind, fn, *args):
        fake.sent.clear()
        fn(*args)
        for cid, d in fake.sent:
            emit(cid, d, kind)

    tx("firmware_query", piper.SearchPiperFirmwareVersion)
    blob = bytearray(88)
    blob[0:8] = b"H-V1.2-1"
    blob[32:38] = b"ARM_MC"
    blob[60:68] = b"S-V1.8-6"
    blob[68:74] = b"250925"
    for i in range(11):
        emit(0x4AF, blob[8 * i:8 * i + 8], "firmware_chunk")
    for m in range(1, 7):
        tx("query_joint_limits", piper.SearchMotorMaxAngleSpdAccLimit, m, 0x01)
        emit(0x473, struct.pack(">BhhH", m, 1500, -1500, 3000) + b"\0", "joint_limits_reply")
    tx("motor_enable", piper.EnableArm, 7)
    tx("mode_ctrl", piper.MotionCtrl_2, 0x01, 0x01, 100, 0x00)
    for k in range(20):
        q = [1000 * k, 20000 + 500 * k, -30000, 0, 45000, -120000]
        tx("joint_targets", piper.JointCtrl, *q)
        tx("gripper_ctrl", piper.GripperCtrl, 1000 * k, 1000, 0x01, 0x00)
        emit(0x2A1, [0x01, 0x00, 0x01, 0x00, 0x01, 0x00, 0x00, 0x00], "arm_status")
        for i, cid in enumerate((0x2A5, 0x2A6, 0x2A7)):
            emit(cid, struct.pack(">ii", q[2 * i], q[2 * i + 1]), "joint_feedback",
                 fields={"first_mdeg": q[2 * i], "second_mdeg": q[2 * i + 1]})
        emit(0x2A8, struct.pack(">ihBB", 1000 * k, 200, 0xC0, 0), "gripper_feedback")
        for m in range(1, 7):
            emit(0x250 + m, struct.pack(">hhi", 10 * k, 500 - 10 * m, 100 * k), "driver_high_speed")
        if k % 5 == 0:
            for m in range(1, 7):
                emit(0x260 + m, struct.pack(">hhbBH", 240, 35, 30, 0x40, 0), "driver_low_speed")
        # The leader on the same bus, feedback and control shifted by 0x10.
        emit(0x2B5, struct.pack(">ii", q[0] + 50, q[1]), "joint_feedback")
    tx("mit_ctrl", piper.JointMitCtrl, 1, 0.5, 0.0, 10.0, 0.8, 1.0)
    tx("motion_ctrl1", piper.EmergencyStop, 0x01)
    # Bad frames.
    emit(0x2A1, [0x01, 0x00], "wrong_length")
    emit(0x2A5, [0] * 8, "extended_id", ext=True)
    emit(0x190, [0x01, 0, 0, 0, 0, 0, 0, 0], "unknown_id")
    fake.sent.clear()
    piper.JointMitCtrl(2, 0.1, 0.0, 10.0, 0.8, 0.0)
    cid, d = fake.sent[0]
    emit(cid, d[:7] + bytes([d[7] ^ 0x01]), "bad_checksum")
    emit(0x121, [0] * 8, "undocumented")
    emit(0x2A6, [0] * 8, "joint_feedback", chan="can_right")

    os.makedirs(out, exist_ok=True)
    log = os.path.join(out, "piper_bus.log")
    with open(log + ".tmp", "w") as f:
        w = CanutilsLogWriter(f)
        for m, _ in rows:
            w.on_message_received(m)
    os.replace(log + ".tmp", log)
    exp = os.path.join(out, "piper_bus.expected.json")
    with open(exp + ".tmp", "w") as f:
        json.dump([e for _, e in rows], f, indent=0)
    os.replace(exp + ".tmp", exp)
    print(f"{len(rows)} frames -> {log}")


if __name__ == "__main__":
    main()
