"""Can *any* small CNN tell, from the image at the scripted close, whether the close will hold?

``critic_probe.py --targets mc`` found that the critic gives successful and failed closes the
same ψ, on the episodes it trained on as on held-out ones. This probe takes the critic out of
the question: a plain supervised classifier (an image trunk, one linear layer, binary
cross-entropy) on the images of the close step alone, label = the episode's success, trained for
``--epochs`` on 75% of a cached scripted dataset (recorded by ``critic_probe.py``) and scored on
the rest (ROC AUC). If even this cannot fit its own training images, the view does not show
what decides the close at this resolution; if it fits and generalises, the critic's head is
where the signal is lost.

    python benchmarks/critic_probe.py --episodes 2000 --steps 1 --targets mc --workers 1
    python benchmarks/close_probe.py --dataset probe/bingrasp_v1_rgb_proprio_64px_scripted2000_s0-v0
    python benchmarks/close_probe.py --dataset ... --trunk small   # a stride-1 first layer

About a minute per trunk on one core at 64 px (1500 training images).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import NatureCNN
from torch import nn

from sb3_q2opt import datasets

sys.path.insert(0, str(Path(__file__).parent))
from critic_probe import roc_auc, split_episodes  # noqa: E402


def close_images(episodes: list) -> tuple[np.ndarray, np.ndarray]:
    """(images (N, 3, H, W) uint8, success (N,)) at each episode's close (one step before the
    end); episodes of one step are skipped."""
    images, labels = [], []
    for ep in episodes:
        t = len(ep.rewards) - 2
        if t < 0:
            continue
        obs = ep.observations["image"] if isinstance(ep.observations, dict) else ep.observations
        images.append(np.asarray(obs[t]).transpose(2, 0, 1))
        labels.append(float(ep.rewards[-1] > 0.5))
    return np.stack(images), np.asarray(labels, dtype=np.float32)


class SmallStrideCNN(nn.Module):
    """Keeps the full resolution for the first layers (stride 1, then 2, 2, 2) before pooling."""

    def __init__(self, channels: int, features_dim: int = 256) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(channels, 32, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.Conv2d(32, 64, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.Conv2d(64, 64, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.AdaptiveAvgPool2d(4),
            nn.Flatten(),
            nn.Linear(64 * 16, features_dim),
            nn.ReLU(),
        )
        self.features_dim = features_dim

    def forward(self, x: th.Tensor) -> th.Tensor:
        return self.net(x)


def make_trunk(name: str, shape: tuple[int, int, int]) -> nn.Module:
    if name == "nature":
        return NatureCNN(spaces.Box(0, 255, shape, np.uint8), features_dim=512)
    if name == "small":
        return SmallStrideCNN(shape[0])
    raise ValueError(f"unknown trunk {name!r}; expected 'nature' or 'small'")


def fit_classifier(
    train: tuple[np.ndarray, np.ndarray],
    test: tuple[np.ndarray, np.ndarray],
    trunk: str,
    epochs: int,
    lr: float = 1e-3,
    batch_size: int = 64,
    seed: int = 0,
    on_eval=None,
):
    """Train trunk + linear layer with binary cross-entropy on ``train`` (images, labels); yield
    (epoch, mean loss, train AUC, held-out AUC) after epoch 1 and every 5th. ``on_eval(epoch,
    score)`` is called just before each yield with ``score(images) -> logits`` (numpy), for
    scoring other images with the classifier of that epoch (close_map.py's test bed)."""
    th.manual_seed(seed)
    rng = np.random.default_rng(seed)
    (x_train, y_train), (x_test, y_test) = train, test
    net = make_trunk(trunk, tuple(x_train.shape[1:]))
    model = nn.Sequential(net, nn.Linear(net.features_dim, 1))
    opt = th.optim.Adam(model.parameters(), lr=lr)
    loss_fn = nn.BCEWithLogitsLoss()

    def score(x: np.ndarray) -> np.ndarray:
        model.eval()
        with th.no_grad():
            batches = [th.as_tensor(x[i : i + 256]).float() / 255.0 for i in range(0, len(x), 256)]
            s = th.cat([model(b) for b in batches])[:, 0].numpy()
        model.train()
        return s

    def auc(x: np.ndarray, y: np.ndarray) -> float:
        s = score(x)
        return roc_auc(s[y > 0.5], s[y < 0.5])

    for epoch in range(1, epochs + 1):
        order = rng.permutation(len(x_train))
        total = 0.0
        for i in range(0, len(order), batch_size):
            idx = order[i : i + batch_size]
            logits = model(th.as_tensor(x_train[idx]).float() / 255.0)[:, 0]
            loss = loss_fn(logits, th.as_tensor(y_train[idx]))
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        if epoch % 5 == 0 or epoch == 1:
            if on_eval is not None:
                on_eval(epoch, score)
            yield epoch, total / len(x_train), auc(x_train, y_train), auc(x_test, y_test)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", required=True, help="a cached dataset id (critic_probe.py's)")
    p.add_argument("--cache", default="runs/probe_cache")
    p.add_argument("--trunk", default="nature", choices=("nature", "small"))
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    th.set_num_threads(args.threads)
    episodes = list(datasets.load(args.dataset, data_path=args.cache).iterate_episodes())
    train, test = split_episodes(episodes, 0.25, args.seed)
    x_train, y_train = close_images(train)
    x_test, y_test = close_images(test)
    print(
        f"{args.dataset}: {len(x_train)} train / {len(x_test)} held-out closes "
        f"(success {y_train.mean():.2f} / {y_test.mean():.2f}), images {x_train.shape[1:]}, "
        f"trunk {args.trunk}",
        flush=True,
    )
    for epoch, loss, tr, te in fit_classifier(
        (x_train, y_train),
        (x_test, y_test),
        args.trunk,
        args.epochs,
        args.lr,
        args.batch_size,
        args.seed,
    ):
        print(
            f"epoch {epoch:3d} | loss {loss:.3f} | train AUC {tr:.3f} | held-out AUC {te:.3f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
