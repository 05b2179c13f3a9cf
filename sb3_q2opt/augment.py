"""Random-shift image augmentation for the train step (DrQ: Kostrikov, Yarats and Fergus 2020,
"Image Augmentation Is All You Need"; their shift is 4 pixels at 84×84).

Each image of a batch is padded by ``pad`` pixels (edge pixels repeated) and cropped back to its
size at a random offset in [0, 2·pad]², independently for s and s'. Only the train step sees
shifted images; acting and evaluation never do.
"""

from __future__ import annotations

from typing import Any

import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space

__all__ = ["random_shift", "shift_observations"]


def random_shift(images: th.Tensor, pad: int, generator: th.Generator | None = None) -> th.Tensor:
    """
    :param images: (B, C, H, W), any dtype (uint8 stays uint8)
    :param pad: the largest shift in pixels (0: images unchanged)
    :param generator: random source of the offsets (None: torch's global RNG)
    :return: the shifted images, same shape and dtype
    """
    if pad <= 0:
        return images
    b, _, h, w = images.shape
    padded = F.pad(images.float(), (pad, pad, pad, pad), mode="replicate")
    dx = th.randint(0, 2 * pad + 1, (b, 1, 1), generator=generator, device=images.device)
    dy = th.randint(0, 2 * pad + 1, (b, 1, 1), generator=generator, device=images.device)
    rows = (th.arange(h, device=images.device).view(1, h, 1) + dy).expand(b, h, w)
    cols = (th.arange(w, device=images.device).view(1, 1, w) + dx).expand(b, h, w)
    batch = th.arange(b, device=images.device).view(b, 1, 1).expand(b, h, w)
    # (B, H, W, C) gathered per pixel, back to (B, C, H, W)
    out = padded.permute(0, 2, 3, 1)[batch, rows, cols].permute(0, 3, 1, 2)
    return out.to(images.dtype)


def shift_observations(
    obs: Any, space: spaces.Space, pad: int, generator: th.Generator | None = None
) -> Any:
    """Shift the image parts of a batch of observations (a tensor or a dict of tensors) of
    ``space``; other parts are returned as they are."""
    if pad <= 0:
        return obs
    if isinstance(space, spaces.Dict):
        return {
            key: shift_observations(value, space[key], pad, generator) for key, value in obs.items()
        }
    if is_image_space(space, check_channels=False) and obs.dim() == 4:
        return random_shift(obs, pad, generator)
    return obs
