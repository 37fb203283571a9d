"""LayerWeights: the working weight of one candidate Linear during a compile (qwc.pipeline's CompileState holds one per
Linear; qwc.lowering turns them into artifact tensors). Its own module, so that lowering imports no pipeline."""
from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class LayerWeights:
    """The transformed weight of one candidate Linear, in the coordinates its quantizer sees.

    ``weight`` [N, K] equals W R diag(s) P: rotated (R), smoothed (s, per input channel) and permuted (P) exactly as
    the activations will be online, so x W^T = (x R / s)[:, perm] weight^T.
    """
    weight: torch.Tensor
    bias: torch.Tensor | None
    smooth: torch.Tensor | None = None   # [K], in rotated coordinates, before the permutation
    perm: torch.Tensor | None = None     # [K] int64; the outlier channels are the trailing ones
    lowered: dict[str, torch.Tensor] | None = None  # weight tensors already quantized by a pass (e.g. GPTQ)
    lora_up: torch.Tensor | None = None  # [N, r] low-rank branch L1 (pass low_rank); ``weight`` is then W - L1 L2
    lora_down: torch.Tensor | None = None  # [r, K] low-rank branch L2, in the same (transformed) input coordinates
    hi_mask: torch.Tensor | None = None  # bool [N, Km] (element) or [Km] (column): main-part weights at w_hi_format
    # per-mode copies (LayerPlan.mode_copies): mode -> its own weight / perm / lowered; ``weight`` / ``perm`` above
    # then mirror the primary copy (the mode called most per policy step), which calibration statistics use
    copies: dict[str, "LayerWeights"] | None = None
