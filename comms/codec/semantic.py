"""The semantic broadcast codec: config, networks, inference API and the shipped-file loader.

Owns the shape of the leader's shared encoder and the followers' decoders (one per receiver
channel condition), the mapping images <-> power-normalised real channel symbols, the
transport quantisation of those symbols, and :func:`load_codec`, the one loader that tests,
SITL and companion mode use for ``models/codec_*.pt``. Training lives in
``comms/codec/train.py`` (+ ``train_config.py``, ``ppo.py``); channels in ``comms/channel.py``.

Layout of one image's symbols: ``k`` complex channel uses as ``2k`` real values
``[re0, im0, re1, im1, ...]`` (the convention of ``comms.channel``), unit mean power per
complex use, so a channel at ``snr_db`` has Es/N0 = snr_db.

Encoder: conv+ReLU (64x64 -> 8x8x64), a linear layer, a Gaussian policy head whose mean is
the symbol vector; decoder: a linear layer, conv / transposed conv + ReLU, Sigmoid. The
linear layers act on the 64 features of each of the 8x8 positions (``nn.Linear`` on the
channel axis): a flat 4096 x 1024 linear layer would be 4 M parameters (16 MB) per network
and blow the file budget, while the conv stack already mixes the whole image.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from torch import nn

from ..dataclass_config import dataclass_from_mapping
from ..channel import CHANNEL_KINDS, normalize_power_torch
from ..quantize import dequantize, quantize
from .weights import WeightsError, load_weights, read_manifest

__all__ = [
    "CODEC_KINDS",
    "ReceiverConfig",
    "CodecConfig",
    "Encoder",
    "Decoder",
    "AdaptiveDecoder",
    "build_encoder",
    "build_decoder",
    "grow_state_dicts",
    "estimate_snr_db",
    "SemanticCodec",
    "SnrRangeWarning",
    "load_codec",
    "images_to_tensor",
    "tensor_to_images",
]

CODEC_KINDS = ("codec_ppo", "codec_mse")
ARCHS = ("plain", "adaptive")
_DOWNSAMPLE = 8  # three stride-2 convs


class SnrRangeWarning(UserWarning):
    """An SNR outside the range a decoder was trained on: the output is an extrapolation."""


@dataclass(frozen=True)
class ReceiverConfig:
    """One follower's channel condition; each gets its own decoder."""

    name: str
    channel: str = "awgn"
    """'awgn' or 'rayleigh' (block fading, one fade per image)."""
    snr_min_db: float = -5.0
    snr_max_db: float = 20.0
    """Training SNR is drawn uniformly in [snr_min_db, snr_max_db] per image (Es/N0, dB)."""
    csi: bool = True
    """Rayleigh only: the receiver knows the fade and equalises (as the digital baseline's
    demapper must), so the decoder sees y/h."""

    def __post_init__(self) -> None:
        if self.channel not in CHANNEL_KINDS:
            raise ValueError(f"receiver {self.name!r}: channel must be one of {CHANNEL_KINDS}, got {self.channel!r}")
        if not (math.isfinite(self.snr_min_db) and math.isfinite(self.snr_max_db)) or self.snr_min_db > self.snr_max_db:
            raise ValueError(f"receiver {self.name!r}: need finite snr_min_db <= snr_max_db, "
                             f"got {self.snr_min_db}, {self.snr_max_db}")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "ReceiverConfig":
        return dataclass_from_mapping(cls, d, "receiver")

    def covers(self, snr_db: float) -> bool:
        return self.snr_min_db <= snr_db <= self.snr_max_db


def _default_receivers() -> tuple[ReceiverConfig, ...]:
    # Two followers, one per channel kind, each over the whole evaluated SNR range: a
    # deployed follower picks the decoder of its channel kind.
    return (ReceiverConfig("awgn", "awgn", -5.0, 20.0, True),
            ReceiverConfig("rayleigh", "rayleigh", -5.0, 20.0, True))


@dataclass(frozen=True)
class CodecConfig:
    """Shape of the codec. Derived values (channel uses, payload size) follow in __post_init__."""

    image_height_px: int = 64
    image_width_px: int = 64
    """The sitl camera's default frame."""
    bandwidth_ratio: float = 1.0 / 24.0
    """Complex channel uses per pixel value (H*W*3). 1/24 gives k = 512 uses = 1024 real
    values = 1024 B at 8 bits: two images/s plus state broadcasts fit 57.6 kbit/s."""
    bits_per_value: int = 8
    """Transport quantisation of each real channel value; 8 bits gives ~40 dB SQNR, far above
    the channel SNRs we serve, so quantisation is not the bottleneck."""
    quant_scale: float = 3.0
    """Quantiser range +-scale; real values have std 1/sqrt(2), so +-4.2 std: clipping is rare."""
    conv_channels: tuple[int, int, int] = (32, 64, 64)
    """Widths of the three stride-2 conv stages (decoder mirrors them)."""
    policy_std: float = 0.1
    """Initial std of the Gaussian policy per real value (SparseSBC's 0.1)."""
    learn_std: bool = True
    """Learn one log-std (state-independent) so PPO can shrink its exploration."""
    receivers: tuple[ReceiverConfig, ...] = field(default_factory=_default_receivers)
    arch: str = "plain"
    """'plain' (the issue-3 networks above) or 'adaptive' (issue 29): the decoder is told the
    SNR it receives at, estimated blind from the received symbols' power, and the erasure
    mask, and modulates its features with them (FiLM, as ADJSCC's attention modules);
    residual blocks add decoder capacity at 16x16 and 32x32. The encoder is the plain one:
    the leader broadcasts one payload to followers at different SNRs and hears nothing back
    from them, so it has no SNR to adapt to."""

    # derived
    channel_uses: int = field(init=False)
    n_real: int = field(init=False)
    latent_channels: int = field(init=False)
    payload_bytes: int = field(init=False)

    def __post_init__(self) -> None:
        h, w = self.image_height_px, self.image_width_px
        if h % _DOWNSAMPLE or w % _DOWNSAMPLE or h < 16 or w < 16:
            raise ValueError(f"image size must be a multiple of {_DOWNSAMPLE} and >= 16, got {h}x{w}")
        recv = tuple(r if isinstance(r, ReceiverConfig) else ReceiverConfig.from_dict(r) for r in self.receivers)
        if not recv:
            raise ValueError("a codec needs at least one receiver (decoder)")
        if len({r.name for r in recv}) != len(recv):
            raise ValueError(f"receiver names must be unique, got {[r.name for r in recv]}")
        object.__setattr__(self, "receivers", recv)
        object.__setattr__(self, "conv_channels", tuple(int(c) for c in self.conv_channels))
        if self.arch not in ARCHS:
            raise ValueError(f"arch must be one of {ARCHS}, got {self.arch!r}")
        if len(self.conv_channels) != 3 or min(self.conv_channels) < 1:
            raise ValueError(f"conv_channels needs three positive widths, got {self.conv_channels}")
        if not 1 <= self.bits_per_value <= 16:
            raise ValueError(f"bits_per_value must be in 1..16, got {self.bits_per_value}")
        if not self.quant_scale > 0:
            raise ValueError(f"quant_scale must be positive, got {self.quant_scale}")
        if not self.policy_std > 0:
            raise ValueError(f"policy_std must be positive, got {self.policy_std}")
        positions = (h // _DOWNSAMPLE) * (w // _DOWNSAMPLE)
        k = self.bandwidth_ratio * h * w * 3
        n_real = 2 * round(k)
        if abs(k - round(k)) > 1e-6 or n_real % positions or n_real == 0:
            raise ValueError(f"bandwidth_ratio {self.bandwidth_ratio} gives k = {k:.3f} channel uses; "
                             f"it must give an integer k with 2k divisible by the {positions} latent "
                             "positions (e.g. 1/24 -> k=512, 1/12 -> k=1024 at 64x64)")
        object.__setattr__(self, "channel_uses", int(round(k)))
        object.__setattr__(self, "n_real", n_real)
        object.__setattr__(self, "latent_channels", n_real // positions)
        object.__setattr__(self, "payload_bytes", math.ceil(n_real * self.bits_per_value / 8))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "CodecConfig":
        return dataclass_from_mapping(cls, d, "codec config")

    def to_dict(self) -> dict:
        """Init fields only (JSON-friendly); derived fields are recomputed on load."""
        out = {}
        for f in dataclasses.fields(self):
            if not f.init:
                continue
            v = getattr(self, f.name)
            if f.name == "receivers":
                v = [dataclasses.asdict(r) for r in v]
            elif isinstance(v, tuple):
                v = list(v)
            out[f.name] = v
        return out

    def receiver_index(self, receiver: int | str) -> int:
        if isinstance(receiver, str):
            for i, r in enumerate(self.receivers):
                if r.name == receiver:
                    return i
            raise ValueError(f"no receiver named {receiver!r}; this codec has {[r.name for r in self.receivers]}")
        if not 0 <= int(receiver) < len(self.receivers):
            raise ValueError(f"receiver index {receiver} out of range 0..{len(self.receivers) - 1}")
        return int(receiver)


class _PerPositionLinear(nn.Module):
    """``nn.Linear`` over the channel axis of a [B, C, H, W] map (the 'linear layer')."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.linear = nn.Linear(c_in, c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.linear(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


class Encoder(nn.Module):
    """Image [B,3,H,W] in [0,1] -> Gaussian policy: mean symbols [B, 2k] (unit power), log-std."""

    def __init__(self, cfg: CodecConfig):
        super().__init__()
        c1, c2, c3 = cfg.conv_channels
        self.features = nn.Sequential(
            nn.Conv2d(3, c1, 5, stride=2, padding=2), nn.ReLU(),
            nn.Conv2d(c1, c2, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(c2, c3, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(c3, c3, 3, padding=1), nn.ReLU(),
        )
        self.linear = _PerPositionLinear(c3, cfg.latent_channels)
        # State-independent log-std, as in CleanRL's continuous PPO; frozen when not learned.
        self.log_std = nn.Parameter(torch.tensor(math.log(cfg.policy_std)), requires_grad=cfg.learn_std)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Deterministic mean symbols (power-normalised), [B, 2k]."""
        z = self.linear(self.features(x - 0.5))
        return normalize_power_torch(z.flatten(1))

    def distribution(self, x: torch.Tensor) -> torch.distributions.Normal:
        mean = self(x)
        return torch.distributions.Normal(mean, self.log_std.exp().expand_as(mean))


class Decoder(nn.Module):
    """Received symbols [B, 2k] -> image [B,3,H,W] in [0,1]."""

    def __init__(self, cfg: CodecConfig):
        super().__init__()
        c1, c2, c3 = cfg.conv_channels
        self.grid = (cfg.image_height_px // _DOWNSAMPLE, cfg.image_width_px // _DOWNSAMPLE)
        self.latent_channels = cfg.latent_channels
        self.linear = _PerPositionLinear(cfg.latent_channels, c3)
        self.body = nn.Sequential(
            nn.ReLU(),
            nn.Conv2d(c3, c3, 3, padding=1), nn.ReLU(),
            nn.ConvTranspose2d(c3, c2, 4, stride=2, padding=1), nn.ReLU(),
            nn.ConvTranspose2d(c2, c1, 4, stride=2, padding=1), nn.ReLU(),
            nn.ConvTranspose2d(c1, 3, 4, stride=2, padding=1), nn.Sigmoid(),
        )

    def forward(self, y: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """``mask`` (erased values, 1 = lost) is ignored: this decoder only sees the zeros."""
        z = y.reshape(y.shape[0], self.latent_channels, *self.grid)
        return self.body(self.linear(z))


SNR_EST_RANGE_DB = (-10.0, 30.0)


def estimate_snr_db(y: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Blind per-image SNR (dB) of received real symbols [B, 2k]: the sent symbols have unit
    power per complex use, so the received power over the values not erased is 1 + N0
    (after zero-forcing, 1 + N0/|h|^2: the effective SNR, what the decoder needs). Clamped to
    ``SNR_EST_RANGE_DB``. No gradient flows through it."""
    with torch.no_grad():
        keep = torch.ones_like(y) if mask is None else 1.0 - mask.to(y.dtype)
        n = keep.sum(-1).clamp_min(2.0) / 2.0
        p = (y * y * keep).sum(-1) / n
        n0 = (p - 1.0).clamp_min(10 ** (-SNR_EST_RANGE_DB[1] / 10))
        return (-10.0 * torch.log10(n0)).clamp(*SNR_EST_RANGE_DB)


class _ResBlock(nn.Module):
    """x + conv(relu(conv(x))) (inner width ``c_mid``), the second conv zero-initialised:
    starts as the identity."""

    def __init__(self, c: int, c_mid: int | None = None):
        super().__init__()
        c_mid = c_mid or c
        self.conv1 = nn.Conv2d(c, c_mid, 3, padding=1)
        self.conv2 = nn.Conv2d(c_mid, c, 3, padding=1)
        nn.init.zeros_(self.conv2.weight)
        nn.init.zeros_(self.conv2.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv2(torch.relu(self.conv1(x)))


class _Film(nn.Module):
    """Per-channel scale and shift from the condition embedding; starts as the identity."""

    def __init__(self, c_embed: int, c: int):
        super().__init__()
        self.linear = nn.Linear(c_embed, 2 * c)
        nn.init.zeros_(self.linear.weight)
        nn.init.zeros_(self.linear.bias)

    def forward(self, x: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        g, b = self.linear(e)[:, :, None, None].chunk(2, dim=1)
        return x * (1.0 + g) + b


class AdaptiveDecoder(nn.Module):
    """Received symbols [B, 2k] + erasure mask -> image, its features modulated (FiLM) by the
    estimated SNR and the erased fraction. The mask enters as a second latent map."""

    EMBED = 32

    def __init__(self, cfg: CodecConfig):
        super().__init__()
        c1, c2, c3 = cfg.conv_channels
        self.grid = (cfg.image_height_px // _DOWNSAMPLE, cfg.image_width_px // _DOWNSAMPLE)
        self.latent_channels = L = cfg.latent_channels
        self.embed = nn.Sequential(nn.Linear(2, self.EMBED), nn.ReLU())
        self.linear = _PerPositionLinear(2 * L, c3)
        self.conv = nn.Conv2d(c3, c3, 3, padding=1)
        self.up1 = nn.ConvTranspose2d(c3, c2, 4, stride=2, padding=1)
        self.res16 = _ResBlock(c2, c2 // 2)
        self.up2 = nn.ConvTranspose2d(c2, c1, 4, stride=2, padding=1)
        self.res32 = _ResBlock(c1)
        self.out = nn.ConvTranspose2d(c1, 3, 4, stride=2, padding=1)
        self.films = nn.ModuleList([_Film(self.EMBED, c) for c in (c3, c3, c2, c1)])

    def forward(self, y: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        b = y.shape[0]
        m = torch.zeros_like(y) if mask is None else mask.to(y.dtype)
        y = y * (1.0 - m)
        cond = torch.stack([estimate_snr_db(y, m) / 10.0, m.mean(-1)], dim=-1)
        e = self.embed(cond)
        f = self.films
        z = torch.cat([y, m], dim=1).reshape(b, 2 * self.latent_channels, *self.grid)
        h = torch.relu(f[0](self.linear(z), e))
        h = torch.relu(f[1](self.conv(h), e))
        h = self.res16(torch.relu(f[2](self.up1(h), e)))
        h = self.res32(torch.relu(f[3](self.up2(h), e)))
        return torch.sigmoid(self.out(h))


def build_encoder(cfg: CodecConfig) -> Encoder:
    """Both archs share the encoder (see ``CodecConfig.arch``)."""
    return Encoder(cfg)


def build_decoder(cfg: CodecConfig) -> nn.Module:
    return AdaptiveDecoder(cfg) if cfg.arch == "adaptive" else Decoder(cfg)


def grow_state_dicts(src: "SemanticCodec", cfg: CodecConfig, encoder: nn.Module,
                     decoders: Sequence[nn.Module]) -> None:
    """Start ``encoder``/``decoders`` (of ``cfg``, adaptive) from a plain codec ``src`` so that
    they compute what ``src`` computes: the added residual blocks and FiLM layers start as the
    identity, the mask's input weights at zero. When ``cfg`` sends more latent channels than
    ``src``, the extra ones start at small random weights in the encoder and zero in the
    decoders (only the power normalisation changes: fine-tuning adapts to it)."""
    if src.config.arch != "plain" or cfg.arch != "adaptive":
        raise ValueError("grow_state_dicts grows a plain codec into an adaptive one")
    if src.config.conv_channels != cfg.conv_channels or len(src.decoders) != len(decoders):
        raise ValueError("grow_state_dicts needs the same conv widths and receivers")
    L0, L = src.config.latent_channels, cfg.latent_channels
    if L < L0:
        raise ValueError(f"cannot shrink {L0} latent channels to {L}")
    with torch.no_grad():
        es = src.encoder.state_dict()
        own = encoder.state_dict()
        for k, v in es.items():
            if k.startswith("linear."):
                own[k][:L0] = v
                own[k][L0:] *= 0.1
            else:
                own[k] = v
        encoder.load_state_dict(own)
        for d0, d in zip(src.decoders, decoders):
            s0, own = d0.state_dict(), d.state_dict()
            own["linear.linear.weight"].zero_()
            own["linear.linear.weight"][:, :L0] = s0["linear.linear.weight"]
            own["linear.linear.bias"] = s0["linear.linear.bias"]
            for new, old in (("conv", "body.1"), ("up1", "body.3"), ("up2", "body.5"), ("out", "body.7")):
                own[f"{new}.weight"], own[f"{new}.bias"] = s0[f"{old}.weight"], s0[f"{old}.bias"]
            d.load_state_dict(own)


def images_to_tensor(images: np.ndarray | torch.Tensor, cfg: CodecConfig) -> torch.Tensor:
    """uint8 [B,H,W,3] (or float in [0,1]) -> float32 [B,3,H,W] in [0,1], with checks."""
    if isinstance(images, torch.Tensor):
        images = images.detach().cpu().numpy()
    images = np.asarray(images)
    want = (cfg.image_height_px, cfg.image_width_px, 3)
    if images.ndim == 3:
        images = images[None]
    if images.ndim != 4 or tuple(images.shape[1:]) != want:
        raise ValueError(f"images must be [B, {want[0]}, {want[1]}, 3] (RGB, channels last), got {images.shape}")
    if images.dtype == np.uint8:
        x = images.astype(np.float32) / 255.0
    elif np.issubdtype(images.dtype, np.floating):
        if not np.all(np.isfinite(images)):
            raise ValueError("images contain NaN or infinite values")
        if images.size and (images.min() < 0.0 or images.max() > 1.0):
            raise ValueError(f"float images must lie in [0, 1] (got {images.min():.3g}..{images.max():.3g}); "
                             "pass uint8 0..255 or divide by 255")
        x = images.astype(np.float32)
    else:
        raise ValueError(f"images must be uint8 or float in [0, 1], got dtype {images.dtype}")
    return torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2)))


def tensor_to_images(x: torch.Tensor) -> np.ndarray:
    """float [B,3,H,W] in [0,1] -> uint8 [B,H,W,3]."""
    a = x.detach().cpu().numpy().transpose(0, 2, 3, 1)
    return np.clip(np.rint(a * 255.0), 0, 255).astype(np.uint8)


class SemanticCodec:
    """Inference wrapper: one shared encoder, one decoder per receiver, no gradients.

    ``encode`` and ``decode`` are pure functions of their inputs (the encoder sends its
    deterministic mean at inference). Call ``torch.set_num_threads(1)`` in the process entry
    point for the per-image timings in ``docs/codec.md``.
    """

    def __init__(self, cfg: CodecConfig, encoder: Encoder | None = None,
                 decoders: Sequence[Decoder] | None = None, manifest: dict | None = None):
        self.config = cfg
        self.encoder = (encoder or build_encoder(cfg)).eval()
        self.decoders = [d.eval() for d in (decoders or [build_decoder(cfg) for _ in cfg.receivers])]
        if len(self.decoders) != len(cfg.receivers):
            raise ValueError(f"{len(self.decoders)} decoders for {len(cfg.receivers)} receivers")
        self.manifest = manifest or {}

    # -- symbols ---------------------------------------------------------------------
    @torch.inference_mode()
    def encode(self, images: np.ndarray | torch.Tensor) -> np.ndarray:
        """Images uint8 [B,H,W,3] (or float in [0,1]) -> real symbols float32 [B, 2k], unit power."""
        return self.encoder(images_to_tensor(images, self.config)).numpy()

    def check_symbols(self, symbols: np.ndarray | torch.Tensor) -> np.ndarray:
        s = symbols.detach().cpu().numpy() if isinstance(symbols, torch.Tensor) else np.asarray(symbols)
        if s.ndim == 1:
            s = s[None]
        if s.ndim != 2 or s.shape[1] != self.config.n_real:
            raise ValueError(f"symbols must be [B, {self.config.n_real}] real values "
                             f"({self.config.channel_uses} complex channel uses), got {s.shape}")
        if not np.issubdtype(s.dtype, np.floating):
            raise ValueError(f"symbols must be floating point, got {s.dtype}")
        if not np.all(np.isfinite(s)):
            raise ValueError("received symbols contain NaN or infinite values; drop the image "
                             "or mark those values in erasure_mask instead")
        return s.astype(np.float32)

    def check_snr(self, snr_db: float, receiver: int | str = 0) -> None:
        """Warn (SnrRangeWarning) if ``snr_db`` lies outside the receiver's training range."""
        r = self.config.receivers[self.config.receiver_index(receiver)]
        if not math.isfinite(snr_db):
            raise ValueError(f"snr_db must be finite, got {snr_db!r}")
        if not r.covers(snr_db):
            warnings.warn(f"SNR {snr_db:.1f} dB is outside receiver {r.name!r}'s trained range "
                          f"[{r.snr_min_db}, {r.snr_max_db}] dB; reconstructions are extrapolated",
                          SnrRangeWarning, stacklevel=2)

    @torch.inference_mode()
    def decode(self, symbols: np.ndarray | torch.Tensor, *, receiver: int | str = 0,
               erasure_mask: np.ndarray | None = None, snr_db: float | None = None,
               as_float: bool = False) -> np.ndarray:
        """Received real symbols [B, 2k] -> images uint8 [B,H,W,3] (float [0,1] if ``as_float``).

        ``erasure_mask`` [B, 2k] bool marks values lost in transport (a missing fragment); they
        are replaced by 0, the mean of the symbols, i.e. "no information". ``snr_db``, if
        given, is checked against the receiver's training range (warning only).
        """
        idx = self.config.receiver_index(receiver)
        mask = None
        if erasure_mask is not None:
            s = symbols.detach().cpu().numpy() if isinstance(symbols, torch.Tensor) else np.array(symbols, dtype=np.float32)
            s = s.reshape(-1, self.config.n_real) if s.ndim == 1 else s
            m = np.asarray(erasure_mask, dtype=bool).reshape(s.shape) if np.size(erasure_mask) == s.size else None
            if m is None:
                raise ValueError(f"erasure_mask must have the symbols' shape {s.shape}, got {np.shape(erasure_mask)}")
            s = np.where(m, 0.0, s).astype(np.float32)  # NaN in erased slots is allowed
            symbols = s
            mask = torch.from_numpy(m.astype(np.float32))
        s = self.check_symbols(symbols)
        if snr_db is not None:
            self.check_snr(float(snr_db), idx)
        out = self.decoders[idx](torch.from_numpy(s), mask)
        return out.numpy().transpose(0, 2, 3, 1) if as_float else tensor_to_images(out)

    # -- transport -------------------------------------------------------------------
    def quantize_payload(self, symbols: np.ndarray) -> np.ndarray:
        """Real symbols -> uint16 codes of ``bits_per_value`` bits (the MAVLink payload values)."""
        return quantize(self.check_symbols(symbols), self.config.bits_per_value, self.config.quant_scale)

    def dequantize_payload(self, codes: np.ndarray) -> np.ndarray:
        return dequantize(codes, self.config.bits_per_value, self.config.quant_scale)

    # -- files -----------------------------------------------------------------------
    def state_dicts(self) -> dict[str, dict]:
        out = {"encoder": self.encoder.state_dict()}
        for r, d in zip(self.config.receivers, self.decoders):
            out[f"decoder/{r.name}"] = d.state_dict()
        return out

    @property
    def n_parameters(self) -> int:
        return sum(p.numel() for m in [self.encoder, *self.decoders] for p in m.parameters())


def load_codec(path: str | Path, *, kind: str | None = None,
               expect: Mapping[str, Any] | None = None) -> SemanticCodec:
    """Load a shipped codec (``models/codec_ppo.pt`` ...), verified by ``comms.codec.weights``.

    ``kind`` is ``'codec_ppo'`` or ``'codec_mse'``; ``None`` accepts either (read from the
    manifest). ``expect`` maps codec-config field names (including derived ones such as
    ``n_real`` or ``payload_bytes``) to required values, e.g. ``{"bits_per_value": 8}``.
    Raises :class:`~comms.codec.weights.WeightsError` on any mismatch or corruption.
    """
    path = Path(path)
    if kind is None:
        kind = read_manifest(path).get("kind")
        if kind not in CODEC_KINDS:
            raise WeightsError(f"{path}: manifest kind {kind!r} is not a codec ({CODEC_KINDS})")
    elif kind not in CODEC_KINDS:
        raise ValueError(f"kind must be one of {CODEC_KINDS}, got {kind!r}")
    built: dict[str, CodecConfig] = {}

    def check(config: dict):
        cfg = CodecConfig.from_dict(config["codec"])
        for key, want in (expect or {}).items():
            if not hasattr(cfg, key):
                raise ValueError(f"expect names unknown codec field {key!r}")
            if getattr(cfg, key) != want:
                return f"{key} is {getattr(cfg, key)!r}, expected {want!r}"
        built["cfg"] = cfg
        return True

    state, manifest = load_weights(path, kind=kind, config_check=check)
    cfg = built["cfg"]
    enc, decs = build_encoder(cfg), [build_decoder(cfg) for _ in cfg.receivers]
    try:
        enc.load_state_dict(state["encoder"])
        for r, d in zip(cfg.receivers, decs):
            d.load_state_dict(state[f"decoder/{r.name}"])
    except (KeyError, RuntimeError) as e:
        raise WeightsError(f"{path}: tensors do not fit the codec its config describes ({e}); "
                           "retrain with the manifest's command") from None
    return SemanticCodec(cfg, enc, decs, manifest)
