"""``segmenter=sam3``: SAM 3 prompted with a text description of the object (the paper's step).

The ``sam3`` package (facebookresearch/sam3) and a checkpoint on disk are needed; nothing is
downloaded. Its image API: ``build_sam3_image_model(checkpoint_path=..., load_from_HF=False,
device=...)``, ``Sam3Processor(model, confidence_threshold=...)``, ``state =
processor.set_image(PIL image)``, ``out = processor.set_text_prompt(state=state, prompt=...)``
with ``out["masks"]`` (N, 1, H, W), ``out["scores"]`` (N,). The prompt is a rough description
of the object (the paper has a multimodal LLM write it; here it is the config key ``prompt``).
The keys: :class:`Sam3Options`.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np
from omegaconf import MISSING

from moomins.errors import BackendUnavailableError, ConfigError
from moomins.init.colour import to_rgb8

ALTERNATIVES = "segmenter=classical (no weights) or segmenter=files (masks from files)"


@dataclass
class Sam3Options:
    """``segmenter=sam3``: SAM 3 prompted with a text description, from a local checkpoint."""

    name: str = "sam3"
    prompt: str = MISSING  # e.g. "a twelve-sided die"
    # path to the SAM 3 checkpoint file (None: run_sam3 says where to get one, or what else to use)
    checkpoint: Optional[str] = MISSING
    device: str = "auto"  # auto | cpu | cuda
    confidence: float = 0.5  # SAM 3 detection score threshold
    min_pixels: int = 20  # masks smaller than this are fragments


def _load_api() -> tuple[Any, Any]:
    try:
        builder = importlib.import_module("sam3.model_builder")
        processor = importlib.import_module("sam3.model.sam3_image_processor")
    except ImportError as error:
        raise BackendUnavailableError(
            f"segmenter=sam3 needs the 'sam3' package, which is not installed ({error}); install "
            f"it with its checkpoint, or use {ALTERNATIVES}") from None
    return builder.build_sam3_image_model, processor.Sam3Processor


def _as_numpy(value: Any) -> np.ndarray:
    if hasattr(value, "detach"):
        value = value.detach().float().cpu().numpy()
    return np.asarray(value)


def run_sam3(image: np.ndarray, options: Sam3Options) -> tuple[np.ndarray, np.ndarray]:
    """Masks (N, H, W) bool and scores (N,) of SAM 3 for ``options.prompt`` on ``image`` (H, W, C)."""
    prompt, checkpoint, device = options.prompt, options.checkpoint, options.device
    if not prompt:
        raise ConfigError("segmenter=sam3 needs segmenter.prompt='a short description of the object'")
    if not checkpoint:
        raise ConfigError(f"segmenter=sam3 needs segmenter.checkpoint=PATH (a local SAM 3 checkpoint; "
                          f"nothing is downloaded), or use {ALTERNATIVES}")
    path = Path(checkpoint).expanduser()
    if not path.is_file():
        raise BackendUnavailableError(f"segmenter.checkpoint={path} is not a file: download the SAM 3 "
                                      f"checkpoint there, or use {ALTERNATIVES}")
    build, Processor = _load_api()
    import torch
    from PIL import Image

    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    model = build(checkpoint_path=str(path), load_from_HF=False, device=device)
    processor = Processor(model, confidence_threshold=options.confidence)
    pil = Image.fromarray(to_rgb8(image))
    with torch.no_grad():
        state = processor.set_image(pil)
        out = processor.set_text_prompt(state=state, prompt=prompt)
    masks = _as_numpy(out["masks"])
    scores = _as_numpy(out.get("scores", np.ones(len(masks))))
    if masks.ndim == 4:
        masks = masks[:, 0]
    H, W = image.shape[:2]
    if len(masks) and masks.shape[1:] != (H, W):
        raise BackendUnavailableError(f"sam3 returned {masks.shape[2]}x{masks.shape[1]} masks for a "
                                      f"{W}x{H} image; this sam3 version is not supported")
    return masks > 0.5, scores.astype(np.float64).reshape(-1)
