"""Features extractors and small layers of the Q2-Opt critics (paper, "Model Architecture").

- :class:`QTOptCNN`: the trunk for large (472×472) images, after QT-Opt's network;
- :class:`AutoCNN`: CnnPolicy's default, picks :class:`QTOptCNN` or SB3's ``NatureCNN`` by size;
- :class:`Q2OptCombinedExtractor` / :class:`BoxScaler`: MultiInputPolicy's default, images and a
  rescaled low-dimensional state;
- :class:`CosineEmbedding`: IQN's τ embedding of Q2F-Opt.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import get_flattened_obs_dim, is_image_space
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, NatureCNN
from torch import nn

__all__ = [
    "LARGE_IMAGE_SIZE",
    "QTOptCNN",
    "image_trunk_class",
    "AutoCNN",
    "Q2OptCombinedExtractor",
    "BoxScaler",
    "CosineEmbedding",
    "mlp",
]

#: Images whose smaller side is at least this many pixels get :class:`QTOptCNN`, smaller ones
#: SB3's :class:`NatureCNN`.
LARGE_IMAGE_SIZE = 256


class QTOptCNN(BaseFeaturesExtractor):
    """
    Image trunk for large (e.g. 472×472) observations, in the spirit of QT-Opt's network
    (Kalashnikov et al. 2018, Fig. 3: a strided 6×6 convolution, max-pooling, stacks of 5×5 and
    3×3 convolutions with pooling, then fully connected layers; 64 channels throughout).

    Lighter than the original (which has 16 convolutions and ~1.2M parameters) so that it runs on
    a CPU: conv 6×6/2 (32) → maxpool 3/3 → 2× conv 5×5 (64) → maxpool 3/3 → 2× conv 3×3 (64) →
    maxpool 2/2 → flatten → linear ``features_dim`` + ReLU. At 472×472 the map before the flatten
    is 64×13×13. The action is merged after this trunk (see :class:`QuantileCritic`) rather than
    between the convolutions, so that CEM evaluates only the small action-dependent part per sample.

    :param observation_space: a channels-first image space (SB3 transposes HWC images itself)
    :param features_dim: size of the output features
    """

    def __init__(self, observation_space: spaces.Box, features_dim: int = 256) -> None:
        super().__init__(observation_space, features_dim)
        n_input_channels = observation_space.shape[0]
        self.cnn = nn.Sequential(
            nn.Conv2d(n_input_channels, 32, kernel_size=6, stride=2),
            nn.ReLU(),
            nn.MaxPool2d(3, 3),
            nn.Conv2d(32, 64, kernel_size=5, padding=2),
            nn.ReLU(),
            nn.Conv2d(64, 64, kernel_size=5, padding=2),
            nn.ReLU(),
            nn.MaxPool2d(3, 3),
            nn.Conv2d(64, 64, kernel_size=3, padding=1),
            nn.ReLU(),
            nn.Conv2d(64, 64, kernel_size=3, padding=1),
            nn.ReLU(),
            nn.MaxPool2d(2, 2),
            nn.Flatten(),
        )
        with th.no_grad():
            n_flatten = self.cnn(th.zeros(1, *observation_space.shape)).shape[1]
        self.linear = nn.Sequential(nn.Linear(n_flatten, features_dim), nn.ReLU())

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.linear(self.cnn(observations))


def image_trunk_class(observation_space: spaces.Box) -> type[BaseFeaturesExtractor]:
    """
    The default image trunk for a channels-first image space: :class:`QTOptCNN` when the smaller
    side is at least :data:`LARGE_IMAGE_SIZE` pixels, SB3's :class:`NatureCNN` otherwise
    (NatureCNN needs at least 36×36).

    :param observation_space: channels-first image space
    :return: the features extractor class
    """
    side = min(observation_space.shape[1:])
    if side < 36:
        raise ValueError(
            f"image observations of {tuple(observation_space.shape)} are too small for the "
            "default CNN trunks (at least 36×36); pass policy_kwargs=dict("
            "features_extractor_class=...) or use a larger image_size"
        )
    return QTOptCNN if side >= LARGE_IMAGE_SIZE else NatureCNN


class AutoCNN(BaseFeaturesExtractor):
    """
    CnnPolicy's default features extractor: :func:`image_trunk_class` picks the trunk by size.

    :param observation_space: channels-first image space
    :param features_dim: output size (default 512 for NatureCNN, 256 for QTOptCNN)
    :param trunk: "auto" (by size, :func:`image_trunk_class`), "nature" or "qtopt"
    """

    def __init__(
        self, observation_space: spaces.Box, features_dim: int | None = None, trunk: str = "auto"
    ) -> None:
        trunks = {"nature": NatureCNN, "qtopt": QTOptCNN}
        if trunk != "auto" and trunk not in trunks:
            raise ValueError(f"unknown image trunk {trunk!r}; expected 'auto', 'nature' or 'qtopt'")
        cls = image_trunk_class(observation_space) if trunk == "auto" else trunks[trunk]
        if features_dim is None:
            features_dim = 256 if cls is QTOptCNN else 512
        super().__init__(observation_space, features_dim)
        self.trunk = cls(observation_space, features_dim=features_dim)

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.trunk(observations)


class Q2OptCombinedExtractor(BaseFeaturesExtractor):
    """
    MultiInputPolicy's default features extractor (like SB3's ``CombinedExtractor``): image keys
    through :class:`AutoCNN` (so 472×472 images get :class:`QTOptCNN`), other keys flattened;
    everything concatenated. For BinGrasp's ``obs_mode="rgb_proprio"`` this merges QT-Opt's
    low-dimensional state (gripper command and measured closure, height, steps left) with the
    image features.

    Unlike SB3's ``CombinedExtractor``, a non-image ``Box`` key with finite bounds is rescaled
    from [low, high] to [−1, 1] (dimensions with low == high pass through unchanged; unbounded
    dimensions too). BinGrasp's state mixes a height in [0, 0.3] m with a step count in [0, 20]:
    unscaled, the few centimetres that decide when to close the gripper would be drowned out.

    :param observation_space: a Dict space
    :param cnn_output_dim: features per image key (None: the trunk's default)
    :param normalized_image: SB3's flag for images already in [0, 1]
    :param trunk: the image trunk, as :class:`AutoCNN`'s
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        cnn_output_dim: int | None = None,
        normalized_image: bool = False,
        trunk: str = "auto",
    ) -> None:
        super().__init__(observation_space, features_dim=1)
        extractors: dict[str, nn.Module] = {}
        total = 0
        for key, subspace in observation_space.spaces.items():
            if is_image_space(subspace, normalized_image=normalized_image):
                extractors[key] = AutoCNN(subspace, features_dim=cnn_output_dim, trunk=trunk)
                total += extractors[key].features_dim
            elif isinstance(subspace, spaces.Box):
                extractors[key] = BoxScaler(subspace)
                total += get_flattened_obs_dim(subspace)
            else:
                extractors[key] = nn.Flatten()
                total += get_flattened_obs_dim(subspace)
        self.extractors = nn.ModuleDict(extractors)
        self._features_dim = total

    def forward(self, observations: dict[str, th.Tensor]) -> th.Tensor:
        return th.cat([ext(observations[k]) for k, ext in self.extractors.items()], dim=1)


class BoxScaler(nn.Module):
    """
    Flattens a ``Box`` observation and maps each bounded dimension from [low, high] to [−1, 1];
    unbounded or constant (low == high) dimensions pass through unchanged.

    :param space: the Box space
    """

    def __init__(self, space: spaces.Box) -> None:
        super().__init__()
        low = np.asarray(space.low, dtype=np.float64).reshape(-1)
        high = np.asarray(space.high, dtype=np.float64).reshape(-1)
        bounded = np.isfinite(low) & np.isfinite(high) & (high > low)
        scale = np.where(bounded, 2.0 / np.where(bounded, high - low, 1.0), 1.0)
        shift = np.where(bounded, -1.0 - low * scale, 0.0)
        self.register_buffer("scale", th.as_tensor(scale, dtype=th.float32))
        self.register_buffer("shift", th.as_tensor(shift, dtype=th.float32))

    def forward(self, x: th.Tensor) -> th.Tensor:
        return th.flatten(x, start_dim=1).float() * self.scale + self.shift


class CosineEmbedding(nn.Module):
    """
    IQN's τ embedding (paper, "Model Architecture"):
    φ_j(τ) = ReLU(Σ_{i=0}^{n−1} cos(π i τ) w_ij + b_j), n = ``n_cos`` (64 in the paper).

    :param embedding_dim: output size (the size of the features it multiplies)
    :param n_cos: number of cosine basis functions n
    """

    def __init__(self, embedding_dim: int, n_cos: int = 64) -> None:
        super().__init__()
        self.n_cos = n_cos
        self.register_buffer(
            "freqs", math.pi * th.arange(n_cos, dtype=th.float32), persistent=False
        )
        self.linear = nn.Linear(n_cos, embedding_dim)

    def forward(self, taus: th.Tensor) -> th.Tensor:
        """
        :param taus: (..., K) quantile levels in [0, 1]
        :return: (..., K, embedding_dim)
        """
        # cos(π i τ) for i = 0..n−1, then the linear map w_ij, b_j and the ReLU
        return th.relu(self.linear(th.cos(taus.unsqueeze(-1) * self.freqs)))


def mlp(in_dim: int, arch: Sequence[int], norm: str, activation_fn: type[nn.Module]) -> nn.Module:
    """Linear → LayerNorm (``norm="layer"``) → activation, one block per width in ``arch``."""
    layers: list[nn.Module] = []
    for width in arch:
        layers.append(nn.Linear(in_dim, width))
        if norm == "layer":
            layers.append(nn.LayerNorm(width))
        layers.append(activation_fn())
        in_dim = width
    return nn.Sequential(*layers)
