"""Write the seed corpora of the coverage-guided fuzz harnesses (tests/fuzz_cov/corpus/<target>/)
from the stack's own encoders: the frames a ground station / companion sends a vehicle, the
telemetry a vehicle sends back, a leader's payload burst and the swarm's states and heartbeats
(RadioProtocol), signed with the harnesses' test key; a camera frame as sitl writes it
(png_with_pose); the scenario files in the tree; the shim's default config; a key file.

    .venv/bin/python scripts/record_fuzz_corpus.py        # rewrites the corpus folders

Deterministic (fixed clock, fixed seeds), so a rerun gives the same bytes; a few KB per target.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import struct
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
from pymavlink.dialects.v20 import common as M  # noqa: E402

from comms.radio.client import RadioConfig, RadioProtocol, UavState  # noqa: E402
from comms.radio.datagram import pack_datagrams  # noqa: E402
from comms.radio.framing import fragment_payload  # noqa: E402
from comms.radio.payload import Footprint, LeaderPose, Payload  # noqa: E402
from comms.radio.signing import LINK_AUTOPILOT, LINK_RADIO, LINK_STATION, FrameSigner  # noqa: E402
from tests.fuzz_cov import CORPUS_DIR  # noqa: E402
from tests.fuzz_cov.common import TEST_KEY, clock, join_datagrams  # noqa: E402


def _pack(mav, msg) -> bytes:
    b = bytes(msg.pack(mav))
    mav.seq = (mav.seq + 1) % 256
    return b


def station_frames() -> list[bytes]:
    """What a ground station (255/190) and the companion (1/191) send vehicle 1."""
    gcs, comp = M.MAVLink(None, srcSystem=255, srcComponent=190), M.MAVLink(None, srcSystem=1, srcComponent=191)
    out = [_pack(gcs, M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)),
           _pack(gcs, M.MAVLink_command_long_message(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 32, 1e5, 0, 0, 0, 0, 0)),
           _pack(gcs, M.MAVLink_command_long_message(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0)),
           _pack(gcs, M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)),
           _pack(gcs, M.MAVLink_command_long_message(1, 1, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 3.0)),
           _pack(gcs, M.MAVLink_param_set_message(1, 1, b"WPNAV_SPEED", 500.0, 9))]
    for k in range(4):
        out.append(_pack(comp, M.MAVLink_set_position_target_local_ned_message(
            100 * k, 1, 1, M.MAV_FRAME_LOCAL_NED, 0b110111000111, 0, 0, 0, 0.2, 0.0, 0.0, 0, 0, 0, 0, 0)))
    out.append(_pack(comp, M.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3)))
    return out


def _event_frame(seq: int) -> bytes:
    """PX4's EVENT (410, not in pymavlink's dialects), as autonomy.flight.autopilot reads it."""
    from autonomy.flight.autopilot import EVENT_CRC_EXTRA, _x25
    payload = struct.pack("<IIHBBB", 0x1234, 5000, seq, 0, 0, 0x44) + b"\x01\x02"
    head = bytes([0xFD, len(payload), 0, 0, seq, 1, 1]) + (410).to_bytes(3, "little")
    crc = _x25(head[1:] + payload + bytes([EVENT_CRC_EXTRA]))
    return head + payload + struct.pack("<H", crc)


def vehicle_frames() -> list[bytes]:
    """Telemetry a vehicle (1/1) sends its companion."""
    v = M.MAVLink(None, srcSystem=1, srcComponent=1)
    out = [_pack(v, M.MAVLink_heartbeat_message(2, 3, 0x81, 4, 4, 3)),
           _pack(v, M.MAVLink_sys_status_message(0x200000 | 0x20, 0x10000020, 0x10000020, 0, 12000, -1, 80, 0, 0, 0, 0, 0, 0)),
           _pack(v, M.MAVLink_extended_sys_state_message(0, 1)),
           _pack(v, M.MAVLink_home_position_message(473977420, 85455940, 488000, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0)),
           _pack(v, M.MAVLink_command_ack_message(400, 0)),
           _pack(v, M.MAVLink_statustext_message(4, b"PreArm: ready"))]
    for k in range(4):
        out.append(_pack(v, M.MAVLink_local_position_ned_message(100 * k, 0.1 * k, 0, -3.0, 0.2, 0, 0)))
        out.append(_pack(v, M.MAVLink_attitude_message(100 * k, 0, 0, 0.1, 0, 0, 0)))
    out.append(_event_frame(7))
    return out


def _sign_event(frame: bytes, link: int, ts: int) -> bytes:
    """EVENT signed by hand, as the spec says (FrameSigner knows only the dialect's CRC_EXTRAs)."""
    from autonomy.flight.autopilot import EVENT_CRC_EXTRA, _x25
    body = bytearray(frame[:10 + frame[1]])
    body[2] |= 1
    body += struct.pack("<H", _x25(bytes(body[1:]) + bytes([EVENT_CRC_EXTRA])))
    body += bytes([link]) + ts.to_bytes(6, "little")
    return bytes(body + hashlib.sha256(TEST_KEY + body).digest()[:6])


def _signed(frames: list[bytes], link: int) -> list[bytes]:
    s = FrameSigner(TEST_KEY, link, clock=clock)
    out = []
    for f in frames:
        if f[7] | f[8] << 8 | f[9] << 16 == 410:
            s.timestamp += 1
            out.append(_sign_event(f, link, s.timestamp))
        else:
            out.append(s.sign(f))
    return out


def radio_traffic() -> list[tuple[int, bytes]]:
    """(sender sysid, datagram) of a leader (1) and a follower (3) on signed air: heartbeats,
    states and one payload burst of 1024 8-bit symbols."""
    cfg = RadioConfig(n_uavs=4)
    lead, foll = (RadioProtocol(i, cfg, signing_key=TEST_KEY) for i in (1, 3))
    for p in (lead, foll):  # the harnesses' clock, not today's
        p._mav.signing.timestamp = int((clock() - 1420070400) * 100_000)
    rng = np.random.default_rng(0)
    payload = Payload.from_values(rng.normal(size=1024), image_id=5, capture_time_us=2_000_000,
                                  pose=LeaderPose(1.0, 2.0, -5.0, 0.3),
                                  footprint=Footprint.axis_aligned(center_north_m=1, center_east_m=2, half_north_m=3,
                                                                   half_east_m=3), bits_per_symbol=8, scale=3.0)
    out = []
    for t in (0.0, 0.1):
        for p in (lead, foll):
            for d in pack_datagrams(p.due_frames(t, UavState(t, (1.0 * p.sysid, 0.0, -5.0), (0.5, 0.0, 0.0))), 1472):
                out.append((p.sysid, d))
    out += [(1, d) for d in pack_datagrams(lead.encode_payload(payload), 1472)]
    return out, payload


def write(target: str, name: str, data: bytes) -> None:
    d = CORPUS_DIR / target
    d.mkdir(parents=True, exist_ok=True)
    (d / name).write_bytes(data)


def main() -> None:
    for t in list(CORPUS_DIR.glob("*")):
        shutil.rmtree(t)
    st, veh = station_frames(), vehicle_frames()
    st_s, veh_s = _signed(st, LINK_STATION), _signed(veh, LINK_AUTOPILOT)
    mode_raw = b"\x00"  # byte 0 even: the input is recorded datagrams (tests/fuzz_cov/common.py)
    for target in ("fastmav", "signing", "sitl_link"):
        write(target, "station_signed", mode_raw + join_datagrams(pack_datagrams(st_s, 1472)))
        write(target, "station_signed_per_frame", mode_raw + join_datagrams(st_s))
    write("fastmav", "station_unsigned", mode_raw + join_datagrams(pack_datagrams(st, 1472)))
    write("fastmav", "vehicle", mode_raw + join_datagrams(pack_datagrams(veh_s, 1472)))
    write("signing", "vehicle_signed", mode_raw + join_datagrams(pack_datagrams(veh_s, 1472)))
    write("autopilot", "vehicle_signed", b"\x00" + join_datagrams(veh_s))  # bit 1 clear: signed link
    write("autopilot", "vehicle_unsigned", b"\x02" + join_datagrams(veh))
    traffic, payload = radio_traffic()
    write("radio_client", "swarm_signed", b"\x00" + join_datagrams([d for _, d in traffic]))
    write("shim", "swarm_signed", b"\x00" + join_datagrams([bytes([(s - 1) | 8]) + d for s, d in traffic]))
    for target in ("radio_client", "shim", "reassembly", "scenario", "shim_config"):  # structured mode seeds
        write(target, "structured", b"\x01" + hashlib.sha256(target.encode()).digest() * 16)
    frags = fragment_payload(payload)
    write("reassembly", "fuzz_bytes", hashlib.sha512(b"reassembly").digest() * 8)
    write("payload", "header_fragment", b"\x00" + frags[0])
    write("payload", "data_fragment", b"\x00" + frags[1])
    write("payload", "data_fragment_fixcrc", b"\x31" + frags[2])
    from sitl.camera import CameraModel, CameraPose, png_with_pose, render_camera
    from sitl.world import SCENARIOS, generate_worlds
    w = generate_worlds(SCENARIOS["sparse"], 1, np.random.default_rng(0))
    img = render_camera(CameraModel(), CameraPose(8.0, 0.0, -5.0, 0.0), w.obstacle_ne_m[0], w.obstacle_radius_m[0])
    write("png_pose", "camera_frame", b"\x00" + png_with_pose(img, CameraPose(8.0, 0.0, -5.0, 0.0), 12.5))
    write("png_pose", "camera_frame_fixcrc", b"\x01" + png_with_pose(img[:8, :8], CameraPose(1.0, 2.0, -3.0, 0.5), 1.0))
    for f in sorted((ROOT / "autonomy" / "configs").glob("*.toml")):
        if "base" in f.read_text() or "arena" in f.read_text():
            write("scenario", f.stem, b"\x01" + f.read_bytes())  # byte 0 % 3 == 1: a .toml file
    for name in ("wall", "cul_de_sac", "lane"):
        write("scenario", name + "_json", b"\x00" + json.dumps(SCENARIOS[name].to_dict()).encode())
    from comms.radio.linkmodel import config_to_mapping
    from comms.radio.shim_config import ShimConfig
    write("shim_config", "default_json", b"\x00" + json.dumps(config_to_mapping(ShimConfig())).encode())
    write("shim_config", "toml", b"\x01seed = 3\nn_uavs = 4\n[channel]\nkind = \"rayleigh\"\n[bandwidth]\nrate_bps = 0\n")
    write("key_file", "hex", TEST_KEY.hex().encode() + b"\n")
    write("key_file", "raw", TEST_KEY)
    total = sum(p.stat().st_size for p in CORPUS_DIR.rglob("*") if p.is_file())
    print(f"{CORPUS_DIR}: {sum(1 for p in CORPUS_DIR.rglob('*') if p.is_file())} files, {total} bytes")


if __name__ == "__main__":
    main()
