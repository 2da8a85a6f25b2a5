#!/usr/bin/env python3
"""Conformance vectors from AgileX's own piper_sdk (PyPI piper-sdk==0.6.2), for robot's tests.

TX: drives piper_sdk's public C_PiperInterface_V2 API with a fake CAN transport that records
every frame instead of sending it (as in shared/reference/piper_protocol.md §13), so the bytes are
what piper_sdk's own encoder puts on the wire.
RX: feeds python-can Messages to piper_sdk's own parser (C_PiperParserV2.DecodeMessage) and reads
back the integers it decoded.

Prints one JSON document on stdout:
  {"sdk_version": "...",
   "tx": [{"api": name, "args": [...], "frames": [[id, "hex"], ...]} | {..., "error": "..."}],
   "rx": [{"id": id, "data": "hex", "fields": {...}}]}
Arguments are piper_sdk's raw integers (0.001 deg, 0.001 mm, ...) except JointMitCtrl's floats.
Deterministic: fixed seed. Usage: piper_sdk_vectors.py [--per-api N]
"""
import argparse
import json
import random
import sys

try:
    import can
    from piper_sdk import C_PiperInterface_V2, C_STD_CAN
    from piper_sdk.protocol.protocol_v2.piper_protocol_v2 import C_PiperParserV2
    from piper_sdk.piper_msgs.msg_v2 import PiperMessage
except ImportError as e:  # the Rust test turns this into a message naming the README command
    print(f"missing Python module: {e.name}", file=sys.stderr)
    sys.exit(3)


class FakeCan:
    CAN_STATUS = C_STD_CAN.CAN_STATUS

    def __init__(self):
        self.sent = []

    def SendCanMessage(self, arbitration_id, data, dlc=8, is_extended_id=False):
        if dlc != 8 or is_extended_id:
            raise AssertionError(f"piper_sdk sent dlc={dlc} ext={is_extended_id}")
        self.sent.append((arbitration_id, bytes(data)))
        return self.CAN_STATUS.SEND_MESSAGE_SUCCESS


def i32(r):
    return r.randint(-(2**31), 2**31 - 1)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--per-api", type=int, default=40)
    n = ap.parse_args().per_api
    r = random.Random(20261213)

    piper = C_PiperInterface_V2("fake0", judge_flag=False, can_auto_init=False)
    fake = FakeCan()
    piper._C_PiperInterface_V2__arm_can = fake  # name-mangled private attribute

    tx = []

    def call(api, *args):
        fake.sent.clear()
        case = {"api": api, "args": list(args)}
        try:
            getattr(piper, api)(*args)
            case["frames"] = [[cid, d.hex()] for cid, d in fake.sent]
        except Exception as e:  # piper_sdk refused the input
            case["error"] = f"{type(e).__name__}: {e}"
        tx.append(case)

    # Fixed vectors from the reference document (§13), then random ones over the valid ranges.
    call("MotionCtrl_2", 0x01, 0x01, 50, 0x00)
    call("MotionCtrl_2", 0x01, 0x04, 100, 0xAD)
    call("MotionCtrl_2", 0x01, 0x01, 0, 0x00, 0, 0x02)
    call("JointCtrl", 10000, 20000, -30000, 0, 45000, -120000)
    call("GripperCtrl", 50000, 1000, 0x01, 0x00)
    call("GripperCtrl", -1000, 100, 1, 0)
    call("JointMitCtrl", 1, 0.5, 0.0, 10.0, 0.8, 1.0)
    call("JointMitCtrl", 4, -1.2, 2.5, 50.0, 1.5, -3.0)
    call("JointMitCtrl", 6, 0.0, 0.0, 0.0, 0.0, 0.0)
    call("JointMitCtrl", 1, 12.5, 45.0, 500.0, 5.0, 8.0)
    call("JointMitCtrl", 1, -12.5, -45.0, 0.0, -5.0, -8.0)
    call("EnableArm", 7)
    call("DisableArm", 7)
    call("EnableArm", 0xFF)
    call("EmergencyStop", 0x01)
    call("EmergencyStop", 0x02)
    call("ResetPiper")
    call("MasterSlaveConfig", 0xFA, 0, 0, 0)
    call("MasterSlaveConfig", 0xFC, 0, 0, 0)
    call("MasterSlaveConfig", 0xFA, 0x10, 0x10, 0x10)
    call("JointConfig", 3, 0xAE)
    call("JointConfig", 7, 0, 0, 500, 0xAE)
    call("JointMaxAccConfig", 6, 300)
    call("MotorAngleLimitMaxSpdSet", 1, 1500, -1500, 3000)
    call("MotorMaxSpdSet", 2, 1500)
    call("ArmParamEnquiryAndConfig", 0x01)
    call("ArmParamEnquiryAndConfig", 0, 0, 0, 0xAE, 0x01)
    call("EndSpdAndAccParamSet", 500, 1000, 800, 1500)
    call("EndSpdAndAccParamSet", 0x7FFF, 0x7FFF, 0x7FFF, 0x7FFF)
    call("CrashProtectionConfig", 1, 2, 3, 4, 5, 6)
    call("GripperTeachingPendantParamConfig", 100, 70, 1)
    call("SearchPiperFirmwareVersion")
    for mode in (0, 1, 2):
        call("ReqMasterArmMoveToHome", mode)
    for k in range(4):
        call("MoveCAxisUpdateCtrl", k)

    for _ in range(n):
        call("MotionCtrl_1", r.randint(0, 2), r.randint(0, 8), r.randint(0, 7))
        call("MotionCtrl_2", r.choice([0, 1, 3, 4, 7]), r.randint(0, 5), r.randint(0, 100),
             r.choice([0x00, 0xAD, 0xFF]), r.randint(0, 255), r.randint(0, 3))
        call("EndPoseCtrl", *[i32(r) for _ in range(6)])
        call("JointCtrl", *[i32(r) for _ in range(6)])
        call("GripperCtrl", i32(r), r.randint(0, 5000), r.randint(0, 3), r.choice([0, 0xAE]))
        call("JointMitCtrl", r.randint(1, 6), r.uniform(-12.5, 12.5), r.uniform(-45, 45),
             r.uniform(0, 500), r.uniform(-5, 5), r.uniform(-8, 8))
        call("MasterSlaveConfig", r.choice([0, 0xFA, 0xFC]), r.choice([0, 0x10, 0x20]),
             r.choice([0, 0x10, 0x20]), r.choice([0, 0x10, 0x20]))
        call(r.choice(["EnableArm", "DisableArm"]), r.choice([1, 2, 3, 4, 5, 6, 7, 0xFF]))
        call("SearchMotorMaxAngleSpdAccLimit", r.randint(1, 6), r.randint(1, 2))
        call("MotorAngleLimitMaxSpdSet", r.randint(1, 6), r.randint(-32768, 32766),
             r.randint(-32768, 32766), r.choice([r.randint(0, 3000), 0x7FFF]))
        call("JointConfig", r.randint(1, 7), r.choice([0, 0xAE]), r.choice([0, 0xAE]),
             r.choice([r.randint(0, 500), 0x7FFF]), r.choice([0, 0xAE]))
        call("ArmParamEnquiryAndConfig", r.randint(0, 4), r.randint(0, 2), r.randint(0, 2),
             r.choice([0, 0xAE]), r.randint(0, 3))
        call("EndSpdAndAccParamSet", *[r.choice([r.randint(0, 0x7FFE), 0x7FFF]) for _ in range(4)])
        call("CrashProtectionConfig", *[r.randint(0, 8) for _ in range(6)])
        call("GripperTeachingPendantParamConfig", r.randint(100, 200), r.choice([0, 70, 100]),
             r.randint(1, 10))

    # Out-of-range inputs: what piper_sdk does (wraps or raises) is recorded for the tests,
    # which assert that robot clamps or refuses instead.
    call("JointMitCtrl", 1, 0.0, 0.0, 10.0, 0.8, 10.0)
    call("JointMitCtrl", 1, 0.0, 50.0, 10.0, 0.8, 0.0)
    call("JointMitCtrl", 1, 0.0, 0.0, -1.0, 0.8, 0.0)
    call("JointMitCtrl", 1, 13.0, 0.0, 10.0, 0.8, 0.0)
    call("GripperCtrl", 0, 5001, 1, 0)
    call("MotionCtrl_2", 0x01, 0xFF, 50, 0)
    call("MotionCtrl_2", 0x02, 0x01, 50, 0)
    call("CrashProtectionConfig", 9, 0, 0, 0, 0, 0)

    # ---------------------------------------------------------------- RX
    parser = C_PiperParserV2()
    rx = []

    def v(x):
        return x.value if hasattr(x, "value") else int(x)

    def feed(cid, data):
        msg = PiperMessage()
        frame = can.Message(arbitration_id=cid, data=bytes(data), is_extended_id=False, timestamp=1.0)
        ok = parser.DecodeMessage(frame, msg)
        case = {"id": cid, "data": bytes(data).hex(), "decoded": bool(ok), "fields": {}}
        f = case["fields"]
        if 0x2A1 == cid:
            s = msg.arm_status_msgs
            f.update(ctrl_mode=v(s.ctrl_mode), arm_status=v(s.arm_status), mode_feed=v(s.mode_feed),
                     teach_status=v(s.teach_status), motion_status=v(s.motion_status),
                     trajectory_num=v(s.trajectory_num), err_code=v(s.err_code))
        elif 0x2A2 <= cid <= 0x2A4:
            e = msg.arm_end_pose
            a, b = {0x2A2: ("X_axis", "Y_axis"), 0x2A3: ("Z_axis", "RX_axis"), 0x2A4: ("RY_axis", "RZ_axis")}[cid]
            f.update(a=getattr(e, a), b=getattr(e, b))
        elif 0x2A5 <= cid <= 0x2A7 or 0x155 <= cid <= 0x157:
            j = msg.arm_joint_feedback if cid >= 0x2A5 else msg.arm_joint_ctrl
            k = (cid - (0x2A5 if cid >= 0x2A5 else 0x155)) * 2 + 1
            f.update(a=getattr(j, f"joint_{k}"), b=getattr(j, f"joint_{k + 1}"))
        elif cid == 0x2A8:
            g = msg.gripper_feedback
            f.update(angle=g.grippers_angle, effort=g.grippers_effort, status=v(g.status_code))
        elif 0x251 <= cid <= 0x256:
            h = getattr(msg, f"arm_high_spd_feedback_{cid - 0x250}")
            # piper_sdk derives "effort" (0.001 N.m) from the current in the message class.
            f.update(speed=h.motor_speed, current=h.current, pos=h.pos, effort=h.cal_effort())
        elif 0x261 <= cid <= 0x266:
            lo = getattr(msg, f"arm_low_spd_feedback_{cid - 0x260}")
            f.update(vol=lo.vol, foc_temp=lo.foc_temp, motor_temp=lo.motor_temp,
                     status=v(lo.foc_status_code), bus_current=lo.bus_current)
        elif cid == 0x473:
            m = msg.arm_feedback_current_motor_angle_limit_max_spd
            f.update(motor=m.motor_num, max=m.max_angle_limit, min=m.min_angle_limit, spd=m.max_joint_spd)
        elif cid == 0x47C:
            m = msg.arm_feedback_current_motor_max_acc_limit
            f.update(motor=m.joint_motor_num, acc=m.max_joint_acc)
        elif cid == 0x476:
            m = msg.arm_feedback_resp_set_instruction
            f.update(index=m.instruction_index, zero_ok=m.is_set_zero_successfully)
        elif cid == 0x478:
            m = msg.arm_feedback_current_end_vel_acc_param
            f.update(lv=m.end_max_linear_vel, av=m.end_max_angular_vel, la=m.end_max_linear_acc,
                     aa=m.end_max_angular_acc)
        elif cid == 0x47B:
            m = msg.arm_crash_protection_rating_feedback
            f.update(levels=[getattr(m, f"joint_{k}_protection_level") for k in range(1, 7)])
        elif cid == 0x47E:
            m = msg.arm_gripper_teaching_param_feedback
            f.update(range_per=m.teaching_range_per, max_range=m.max_range_config,
                     friction=m.teaching_friction)
        elif cid == 0x151:
            m = msg.arm_motion_ctrl_2
            f.update(ctrl_mode=v(m.ctrl_mode), move_mode=v(m.move_mode), spd=m.move_spd_rate_ctrl,
                     mit_mode=v(m.mit_mode), residence_time=m.residence_time)
        elif cid == 0x159:
            g = msg.arm_gripper_ctrl
            f.update(angle=g.grippers_angle, effort=g.grippers_effort, status=v(g.status_code),
                     set_zero=v(g.set_zero))
        elif cid == 0x4AF:
            f.update(firmware=bytes(msg.firmware_data).hex())
        rx.append(case)

    def be(x, n, signed=True):
        return list(int(x).to_bytes(n, "big", signed=signed))

    # Reference-document vectors.
    feed(0x2A1, [0x01, 0x00, 0x01, 0x00, 0x01, 0x00, 0x02, 0x05])
    feed(0x2A8, [0x00, 0x00, 0xC3, 0x50, 0x03, 0xE8, 0xC0, 0x00])
    feed(0x251, [0x01, 0xF4, 0xFC, 0x18, 0x00, 0x00, 0x03, 0xE8])
    feed(0x254, [0xFF, 0x38, 0x01, 0xF4, 0xFF, 0xFF, 0xFC, 0x18])
    feed(0x261, [0x01, 0xA4, 0x00, 0x23, 0x1E, 0x40, 0x00, 0x7B])
    feed(0x473, [0x01, 0x05, 0xDC, 0xFA, 0x24, 0x0B, 0xB8, 0x00])
    feed(0x47C, [0x01, 0x01, 0xF4, 0, 0, 0, 0, 0])
    feed(0x476, [0x75, 0x01, 0, 0, 0, 0, 0, 0])
    feed(0x151, [0x01, 0x01, 0x64, 0xAD, 0, 0, 0, 0])
    feed(0x155, [0xFF, 0xFE, 0x9C, 0x66, 0, 0, 0, 0])
    feed(0x2A1, [0x09, 0x10, 0x09, 0x09, 0x05, 0, 0, 0])  # unknown enum bytes
    for _ in range(n):
        feed(0x2A1, [r.randint(0, 7), r.randint(0, 0x0F), r.randint(0, 5), r.randint(0, 7),
                     r.randint(0, 1), r.randint(0, 255)] + be(r.randint(0, 0xFFFF), 2, False))
        for cid in range(0x2A2, 0x2A8):
            feed(cid, be(i32(r), 4) + be(i32(r), 4))
        for cid in range(0x155, 0x158):
            feed(cid, be(i32(r), 4) + be(i32(r), 4))
        feed(0x2A8, be(i32(r), 4) + be(r.randint(-32768, 32767), 2) + [r.randint(0, 255), 0])
        m = r.randint(1, 6)
        feed(0x250 + m, be(r.randint(-32768, 32767), 2) + be(r.randint(-32768, 32767), 2) + be(i32(r), 4))
        feed(0x260 + m, be(r.randint(0, 65535), 2, False) + be(r.randint(-32768, 32767), 2)
             + be(r.randint(-128, 127), 1) + [r.randint(0, 255)] + be(r.randint(0, 65535), 2, False))
        feed(0x473, [m] + be(r.randint(-32768, 32766), 2) + be(r.randint(-32768, 32766), 2)
             + be(r.randint(0, 0x7FFE), 2, False) + [0])
        feed(0x47C, [m] + be(r.randint(0, 65535), 2, False) + [0] * 5)
        feed(0x476, [r.randint(0, 255), r.randint(0, 1), 0, 0, 0, 0, 0, 0])
        feed(0x478, sum((be(r.randint(0, 0x7FFE), 2, False) for _ in range(4)), []))
        feed(0x47B, [r.randint(0, 8) for _ in range(6)] + [0, 0])
        feed(0x47E, [r.randint(100, 200), r.choice([0, 70, 100]), r.randint(1, 10), 0, 0, 0, 0, 0])
        feed(0x151, [r.choice([0, 1, 3, 4, 7]), r.randint(0, 5), r.randint(0, 100),
                     r.choice([0, 0xAD, 0xFF]), r.randint(0, 255), 0, 0, 0])
        feed(0x159, be(i32(r), 4) + be(r.randint(0, 5000), 2, False) + [r.randint(0, 3), r.choice([0, 0xAE])])
        feed(0x4AF, [r.randint(0x20, 0x7E) for _ in range(8)])

    json.dump({"sdk_version": str(piper.GetCurrentSDKVersion()), "tx": tx, "rx": rx}, sys.stdout)


if __name__ == "__main__":
    main()
