"""comms.radio: how symbols and states cross the swarm's MAVLink radio, and the shim that plays the air.
Payload format, fragmentation and reassembly, datagrams, signing, the link model, the agents' client.

Names are loaded on first use (PEP 562); nothing here needs torch.
"""

from ..lazy import lazy_exports

_EXPORTS = {
    "comms.radio.payload": ["Payload", "PayloadHeader", "LeaderPose", "Footprint", "Scheme", "PayloadError"],
    "comms.radio.reassembly": ["Reassembler", "ReassemblyConfig", "ReceivedPayload"],
    "comms.radio.client": ["RadioLink", "RadioProtocol", "RadioConfig", "UavState", "NeighbourState", "link_budget",
                           "LinkBudget", "state_rate_for"],
    "comms.radio.shim_config": ["ShimConfig", "load_config", "DEFAULT_PORT"],
    "comms.radio.shim_core": ["ShimCore"],
}
__all__, __getattr__, __dir__ = lazy_exports("comms.radio", _EXPORTS)
