"""comms.codec: what turns a leader's image into channel symbols and back, and how good that is.
The semantic codec (networks, training, evaluation), the digital baseline and the weights format.

Names are loaded on first use (PEP 562), so ``import comms.codec`` pulls in neither torch nor Sionna.
"""

from ..lazy import lazy_exports

_EXPORTS = {
    "comms.codec.weights": ["save_weights", "load_weights", "read_manifest", "WeightsError"],
    "comms.codec.semantic": ["CodecConfig", "ReceiverConfig", "SemanticCodec", "load_codec", "SnrRangeWarning"],
    "comms.codec.digital": ["DIGITAL_SCHEMES", "DigitalScheme", "digital_transmit", "link_plan", "HevcIntra"],
    "comms.codec.digital_payload": ["DigitalImageLink"],
}
__all__, __getattr__, __dir__ = lazy_exports("comms.codec", _EXPORTS)
