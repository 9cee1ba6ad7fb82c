"""comms: everything between the leader's encoder and a follower's decoder.

Two sub-packages: ``comms.codec`` (the semantic codec, PPO- and MSE-trained, its evaluation,
the digital baseline HEVC + 5G LDPC + QAM, and the weights format) and ``comms.radio`` (the
payload format and its MAVLink fragmentation/reassembly, datagrams, signing, the link model,
the agents' radio client and the radio shim). What both use stays here: the channel models,
the quantiser, config loading and lazy exports. ``comms`` imports no other package of ours.

Names are loaded on first use (PEP 562), so ``import comms`` stays light: the shim needs
neither torch nor Sionna.
"""

from .codec import _EXPORTS as _CODEC_EXPORTS
from .lazy import lazy_exports
from .radio import _EXPORTS as _RADIO_EXPORTS

_EXPORTS = {
    "comms.channel": ["CHANNEL_KINDS", "apply_channel_np", "apply_channel_torch", "normalize_power_np",
                      "normalize_power_torch", "real_to_complex", "complex_to_real", "noise_variance"],
    "comms.quantize": ["quantize", "dequantize", "quantization_noise_power"],
    "comms.dataclass_config": ["dataclass_from_mapping"],
    **_CODEC_EXPORTS,
    **_RADIO_EXPORTS,
}
__all__, __getattr__, __dir__ = lazy_exports("comms", _EXPORTS)
