"""The sparse landmark recognizer (paper Sec. 3.3): a transformer over a query's keypoints.

Each keypoint is one token: its descriptor (projected to the model width) plus an MLP encoding of its
normalised (u, v). A stack of pre-norm self-attention blocks mixes the tokens of one image; a linear
head gives lambda_l + 1 logits per keypoint (class 0 = "no 3D point in the map").
"""
from __future__ import annotations

import dataclasses
import logging
import threading
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .. import PramError
from ..config import RECOGNIZER_PRESETS, RecognizerConfig
from ..io_utils import atomic_path

logger = logging.getLogger("pram")

CHECKPOINT_FORMAT = "pram-recognizer"
CHECKPOINT_VERSION = 1

# predict never changes the module's mode (another thread may be using it): it turns dropout off for
# the calling thread only
_THREAD = threading.local()


def _dropout_on(module: nn.Module) -> bool:
    return module.training and not getattr(_THREAD, "predicting", False)


def recognizer_config(preset: str, descriptor_dim: int, num_classes: int, **overrides: Any) -> RecognizerConfig:
    if preset not in RECOGNIZER_PRESETS:
        raise PramError(f"unknown recognizer preset {preset!r}; choose from {', '.join(RECOGNIZER_PRESETS)}")
    values = {**RECOGNIZER_PRESETS[preset], **overrides}
    return RecognizerConfig(preset=preset, descriptor_dim=descriptor_dim, num_classes=num_classes, **values)


def normalize_keypoints(kpts: torch.Tensor, image_size: torch.Tensor) -> torch.Tensor:
    """Pixels -> roughly [-1, 1] around the image centre, same scale on both axes.
    kpts (..., N, 2), image_size (..., 2) as (W, H)."""
    size = image_size.to(kpts).unsqueeze(-2)
    return (kpts - size / 2) / (size.max(-1, keepdim=True).values / 2)


class PositionEncoder(nn.Module):
    """MLP of (u, v): 2 -> hidden... -> width (paper: hidden 32, 64, 128, 256)."""

    def __init__(self, hidden: tuple[int, ...], width: int):
        super().__init__()
        layers: list[nn.Module] = []
        c = 2
        for h in hidden:
            layers += [nn.Linear(c, h), nn.LayerNorm(h), nn.GELU()]
            c = h
        layers.append(nn.Linear(c, width))
        self.mlp = nn.Sequential(*layers)

    def forward(self, uv: torch.Tensor) -> torch.Tensor:
        return self.mlp(uv)


class Block(nn.Module):
    """Pre-norm transformer block (LayerNorm before attention and MLP): trains stably at high lr."""

    def __init__(self, width: int, num_heads: int, mlp_ratio: float, dropout: float):
        super().__init__()
        if width % num_heads:
            raise PramError(f"recognizer width {width} is not divisible by {num_heads} heads")
        self.num_heads = num_heads
        self.norm1 = nn.LayerNorm(width)
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        self.norm2 = nn.LayerNorm(width)
        hidden = int(width * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.GELU(), nn.Linear(hidden, width))
        self.dropout = dropout

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        b, n, c = x.shape
        q, k, v = self.qkv(self.norm1(x)).view(b, n, 3, self.num_heads, c // self.num_heads).permute(2, 0, 3, 1, 4)
        attn_mask = None if mask is None else mask[:, None, None, :]  # True = attend
        train = _dropout_on(self)
        a = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask, dropout_p=self.dropout if train else 0.0)
        a = a.transpose(1, 2).reshape(b, n, c)
        x = x + F.dropout(self.proj(a), self.dropout, train)
        return x + F.dropout(self.mlp(self.norm2(x)), self.dropout, train)


class Recognizer(nn.Module):
    def __init__(self, config: RecognizerConfig):
        super().__init__()
        if config.descriptor_dim <= 0 or config.num_classes < 2:
            raise PramError(f"recognizer needs descriptor_dim > 0 and num_classes >= 2, got "
                            f"{config.descriptor_dim} and {config.num_classes}")
        self.config = config
        w = config.width
        # Unit-norm descriptors have tiny entries: normalising them first keeps the descriptor on par
        # with the position encoding at initialisation (else position dominates and learning stalls).
        self.desc_proj = nn.Sequential(nn.LayerNorm(config.descriptor_dim), nn.Linear(config.descriptor_dim, w))
        self.pos_enc = PositionEncoder(tuple(config.pos_hidden), w)
        self.blocks = nn.ModuleList(
            Block(w, config.num_heads, config.mlp_ratio, config.dropout) for _ in range(config.num_blocks))
        self.norm = nn.LayerNorm(w)
        self.head = nn.Linear(w, config.num_classes)

    @property
    def num_classes(self) -> int:
        return self.config.num_classes

    def forward(self, keypoints: torch.Tensor, descriptors: torch.Tensor, image_size: torch.Tensor,
                mask: torch.Tensor | None = None) -> torch.Tensor:
        """keypoints (B, N, 2) pixels, descriptors (B, N, D), image_size (B, 2) as (W, H),
        mask (B, N) bool, True for real tokens. Returns logits (B, N, num_classes)."""
        x = self.desc_proj(descriptors) + self.pos_enc(normalize_keypoints(keypoints, image_size))
        for blk in self.blocks:
            x = blk(x, mask)
        return self.head(self.norm(x))

    @torch.inference_mode()
    def predict(self, keypoints: np.ndarray, descriptors: np.ndarray, image_size: tuple[int, int],
                max_tokens: int | None = None) -> np.ndarray:
        """One image: keypoints (N, 2), descriptors (N, D), image_size (W, H) -> probabilities (N, L+1).
        max_tokens: the keypoints are cut into ceil(N / max_tokens) interleaved sets (keypoint i goes to
        set i mod k), each seen by the transformer on its own, in one batch; None: all together."""
        if len(keypoints) == 0:
            return np.zeros((0, self.num_classes), np.float32)
        if descriptors.shape[1] != self.config.descriptor_dim:
            raise PramError(f"recognizer expects {self.config.descriptor_dim}-d descriptors, "
                            f"got {descriptors.shape[1]}-d")
        _THREAD.predicting = True  # as in eval mode, without changing the mode (thread-safe)
        try:
            return self._probabilities(keypoints, descriptors, image_size, max_tokens)
        finally:
            _THREAD.predicting = False

    def _probabilities(self, keypoints: np.ndarray, descriptors: np.ndarray, image_size: tuple[int, int],
                       max_tokens: int | None = None) -> np.ndarray:
        dev = next(self.parameters()).device
        n = len(keypoints)
        k = 1 if not max_tokens or n <= max_tokens else -(-n // int(max_tokens))
        m = -(-n // k)  # tokens per set
        order = np.arange(m * k).reshape(m, k).T.reshape(-1)  # set j: keypoints j, j + k, j + 2k, ...
        valid = order < n
        take = np.where(valid, order, 0)
        kp = torch.as_tensor(np.asarray(keypoints, np.float32)[take].reshape(k, m, 2), device=dev)
        de = torch.as_tensor(np.asarray(descriptors, np.float32)[take].reshape(k, m, -1), device=dev)
        size = torch.tensor([image_size] * k, dtype=torch.float32, device=dev)
        mask = None if valid.all() else torch.as_tensor(valid.reshape(k, m), device=dev)
        prob = self(kp, de, size, mask).softmax(-1).reshape(k * m, -1).float().cpu().numpy()
        out = np.empty((n, prob.shape[1]), np.float32)
        out[order[valid]] = prob[valid]
        return out

    def predict_labels(self, keypoints: np.ndarray, descriptors: np.ndarray, image_size: tuple[int, int]
                       ) -> np.ndarray:
        """One image -> the predicted label of each keypoint (0..L), see predicted_labels."""
        return predicted_labels(self.predict(keypoints, descriptors, image_size), self.config.train_label0_share)


def predicted_labels(probabilities: np.ndarray | torch.Tensor, label0_share: float = 0.0) -> np.ndarray | torch.Tensor:
    """The label of each keypoint (the argmax of the true-frequency posterior) from the recognizer's
    probabilities (N, L+1). The paper's loss weights label 0 by 1 - r and the landmarks by r (r = the
    label-0 share of the training keypoints), which scales the model's odds of 0 against any
    landmark by (1 - r) / r; the label that is most often right undoes that. Parameter-free; the
    localizer's outlier test (lambda_s on P(0)) keeps the raw probabilities, as in the paper."""
    if not 0.0 < label0_share < 1.0 or len(probabilities) == 0:
        return probabilities.argmax(-1)
    scale = label0_share / (1.0 - label0_share)
    p = probabilities.clone() if isinstance(probabilities, torch.Tensor) else np.array(probabilities, copy=True)
    p[..., 0] = p[..., 0] * scale
    return p.argmax(-1)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def save_recognizer(path: Path | str, model: Recognizer, map_id: str, **extra: Any) -> Path:
    """Write a checkpoint holding the weights, the model config and the map it was trained for."""
    path = Path(path)
    ckpt = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "map_id": map_id,
            "config": dataclasses.asdict(model.config),
            "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()}, **extra}
    with atomic_path(path) as tmp:
        torch.save(ckpt, tmp)
    return path


def read_checkpoint(path: Path | str) -> dict:
    path = Path(path)
    if not path.is_file():
        raise PramError(f"recognizer checkpoint not found: {path} (run `pram train`)")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for truncated / foreign files
        raise PramError(f"cannot read recognizer checkpoint {path}: {type(e).__name__}") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise PramError(f"{path} is not a pram recognizer checkpoint")
    return ckpt


def _config_from_dict(d: dict) -> RecognizerConfig:
    known = {f.name for f in dataclasses.fields(RecognizerConfig)}
    d = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in known}
    return RecognizerConfig(**d)


def load_recognizer(path: Path | str, expected_map_id: str | None, device: torch.device | str | None = None
                    ) -> Recognizer:
    """Load a recognizer; PramError if it was trained for another map or the file is not one.
    expected_map_id None skips the map check (inspection only)."""
    ckpt = read_checkpoint(path)
    if expected_map_id is not None and ckpt.get("map_id") != expected_map_id:
        raise PramError(f"recognizer {path} was trained for map {ckpt.get('map_id')}, not this map "
                        f"({expected_map_id}); run `pram train` again")
    try:
        model = Recognizer(_config_from_dict(ckpt["config"]))
        model.load_state_dict(ckpt["state_dict"])
    except (KeyError, RuntimeError, TypeError) as e:
        raise PramError(f"corrupt recognizer checkpoint {path}: {str(e).splitlines()[0]}") from None
    if device is None:
        device = "cuda" if torch.cuda.is_available() else "cpu"
    return model.to(device).eval()
