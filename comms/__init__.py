"""comms: everything between the leader's encoder and a follower's decoder.

Channel models and the quantiser, the semantic codec (PPO- and MSE-trained) and its
weights format, the digital baseline (HEVC + 5G LDPC + QAM), the payload format and its
MAVLink fragmentation/reassembly, the agents' radio client and the radio shim. ``comms``
imports no other package of ours.

Names are loaded on first use (PEP 562), so ``import comms`` stays light: the shim needs
neither torch nor Sionna.
"""

from .lazy import lazy_exports

_EXPORTS = {
    "comms.channel": ["CHANNEL_KINDS", "apply_channel_np", "apply_channel_torch", "normalize_power_np",
                      "normalize_power_torch", "real_to_complex", "complex_to_real", "noise_variance"],
    "comms.quantize": ["quantize", "dequantize", "quantization_noise_power"],
    "comms.weights": ["save_weights", "load_weights", "read_manifest", "WeightsError"],
    "comms.dataclass_config": ["dataclass_from_mapping"],
    "comms.codec": ["CodecConfig", "ReceiverConfig", "SemanticCodec", "load_codec", "SnrRangeWarning"],
    "comms.digital": ["DIGITAL_SCHEMES", "DigitalScheme", "digital_transmit", "link_plan", "HevcIntra"],
    "comms.digital_payload": ["DigitalImageLink"],
    "comms.payload": ["Payload", "PayloadHeader", "LeaderPose", "Footprint", "Scheme", "PayloadError"],
    "comms.reassembly": ["Reassembler", "ReassemblyConfig", "ReceivedPayload"],
    "comms.radio": ["RadioLink", "RadioProtocol", "RadioConfig", "UavState", "NeighbourState", "link_budget",
                    "LinkBudget", "state_rate_for"],
    "comms.shim": ["ShimConfig", "ShimCore", "load_config", "DEFAULT_PORT"],
}
__all__, __getattr__, __dir__ = lazy_exports("comms", _EXPORTS)
