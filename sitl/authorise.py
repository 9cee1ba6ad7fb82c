"""Who a simulated vehicle obeys, and commands it refuses before acting on them.

A small gate in front of :class:`sitl.vehicle.MavVehicle`, kept apart from the flavour
behaviour so that both can change without touching each other.

- **GCS system-id enforcement** (ArduPilot flavour), as ArduPilot's
  ``GCS_MAVLINK::accept_packet`` does it: with enforcement on, a packet is accepted only
  from the vehicle's own system id (its companion computers), from the ground station's
  system id, or if it is RADIO / RADIO_STATUS (radios cannot be configured with a system
  id); every other packet is dropped before any handler sees it, and counted. The flavour
  mimics ArduCopter 4.5 (AUTOPILOT_VERSION 4.5.0), whose parameters are ``SYSID_ENFORCE``
  (0/1) and ``SYSID_MYGCS`` (default 255). ArduPilot 4.7 renamed them ``MAV_GCS_SYSID``
  (with ``MAV_GCS_SYSID_HI`` for a range) and bit 0 of ``MAV_OPTIONS``. PX4 has no such
  option: its protection is signing (``comms.radio.signing``).
- **Non-finite command parameters** are read parameter by parameter as the autopilots read
  them (:mod:`sitl.command_params`): ignored where the command does not use them, given
  MAVLink's meaning where NaN has one, refused with MAV_RESULT_DENIED otherwise.
- **A forced disarm never bricks the vehicle**: a vehicle disarmed in the air falls; once
  it is on the ground it is landed again, so it can be re-armed.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as M

__all__ = ["RADIO_MSG_IDS", "sender_allowed", "settle_disarmed"]

MAV_MSG_ID_RADIO = 166  # ardupilotmega dialect; not in common
RADIO_MSG_IDS = frozenset({MAV_MSG_ID_RADIO, M.MAVLINK_MSG_ID_RADIO_STATUS})


def sender_allowed(*, own_sysid: int, enforce: bool, gcs_sysid: int, msg) -> bool:
    """ArduPilot's accept_packet: own system (companions), the GCS, radios; everyone when
    enforcement is off."""
    sysid = msg.get_srcSystem()
    if not enforce or sysid == own_sysid or sysid == gcs_sysid:
        return True
    return msg.get_msgId() in RADIO_MSG_IDS


def settle_disarmed(vehicle, pos_down_m: float) -> None:
    """A disarmed vehicle that was airborne (a forced disarm) is on the ground once it has
    fallen there: landed, no take-off pending, so ARM works again."""
    if vehicle.airborne and pos_down_m > -0.05:
        vehicle.landed_state = M.MAV_LANDED_STATE_ON_GROUND
        vehicle.takeoff_target_m = None
        vehicle.setpoint = None
