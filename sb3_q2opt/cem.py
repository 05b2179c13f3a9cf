r"""Batched cross-entropy method (CEM) over mixed continuous / binary action dimensions.

QT-Opt (Kalashnikov et al. 2018) and Q2-Opt (Bodnar et al., "Quantile QT-Opt", section "Quantile
QT-Opt": :math:`\pi(s) = \arg\max_a \psi(q(s, a))`; "Experimental Setup": two iterations of CEM
with 64 samples each) pick actions by maximising the critic's score with CEM. Actions live in the
normalised box :math:`[-1, 1]^A` (SB3's scaled actions); dimensions listed in ``binary_dims``
(BinGrasp's gripper and terminate, ``env.unwrapped.binary_action_dims``) take the values -1.0 and
+1.0 only.

Per state, CEM keeps a diagonal Gaussian :math:`N(\mu, \sigma^2)` over the continuous dimensions
and independent Bernoulli probabilities :math:`p` (of +1) over the binary ones:

1. sample ``samples`` actions: continuous :math:`\text{clip}(\mu + \sigma\epsilon, -1, 1)`,
   :math:`\epsilon \sim N(0, I)`; binary +1 with probability :math:`p`, else -1;
2. score them with one call ``score_fn(actions)`` on all states at once, shape (B, S, A) -> (B, S);
3. refit :math:`\mu, \sigma` (floored at ``min_std``) and :math:`p` to the ``elites`` best samples;

repeated ``iterations`` times; the result is the best-scoring sample seen over all iterations.
First iteration: by default (``init_std=None``) continuous dimensions are uniform on [-1, 1], the
broadest distribution on the box; with ``init_std`` set they are :math:`N(0, \text{init\_std}^2)`
clipped. Binary dimensions start at :math:`p = 0.5`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable

import torch

__all__ = ["CEM", "random_actions"]


def _check_int(name: str, value: object, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"CEM: {name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _check_binary_dims(binary_dims: Iterable[int], action_dim: int) -> tuple[int, ...]:
    try:
        dims = tuple(binary_dims)
    except TypeError:
        raise ValueError(f"binary_dims must be an iterable of ints, got {binary_dims!r}") from None
    for d in dims:
        if isinstance(d, bool) or not hasattr(d, "__index__"):  # ints, numpy integers
            raise ValueError(f"binary_dims must hold integers, got {dims!r}")
        if not 0 <= int(d) < action_dim:
            raise ValueError(
                f"binary_dims {dims!r}: dimension {d} is out of range for action_dim {action_dim}"
            )
    dims = tuple(int(d) for d in dims)
    if len(set(dims)) != len(dims):
        raise ValueError(f"binary_dims {dims!r} contains duplicates")
    return tuple(sorted(dims))


def _check_generator(generator: torch.Generator | None, device: torch.device) -> None:
    if generator is not None and generator.device.type != device.type:
        raise ValueError(
            f"the generator is on {generator.device}, but the samples are drawn on {device}; "
            "pass a torch.Generator created on the same device"
        )


def random_actions(
    batch_size: int,
    action_dim: int,
    binary_dims: Iterable[int] = (),
    generator: torch.Generator | None = None,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Uniformly random actions, e.g. for epsilon-greedy exploration: continuous dimensions uniform
    on [-1, 1], binary dimensions -1.0 or +1.0 with probability 1/2 each.

    :param batch_size: number of actions B (>= 1)
    :param action_dim: action dimension A (>= 1)
    :param binary_dims: indices of the binary dimensions
    :param generator: random source (on ``device``); torch's global RNG when ``None``
    :param device: device of the result
    :param dtype: floating dtype of the result
    :return: tensor (B, A)
    """
    batch_size = _check_int("batch_size", batch_size, 1)
    action_dim = _check_int("action_dim", action_dim, 1)
    dims = _check_binary_dims(binary_dims, action_dim)
    device = torch.device(device)
    _check_generator(generator, device)
    actions = torch.rand(batch_size, action_dim, generator=generator, device=device, dtype=dtype)
    actions = actions * 2.0 - 1.0
    if dims:
        idx = torch.tensor(dims, device=device)
        actions[:, idx] = torch.where(actions[:, idx] >= 0, 1.0, -1.0).to(dtype)
    return actions


class CEM:
    """Cross-entropy method maximising a batched score over actions in [-1, 1]^A.

    :param action_dim: action dimension A
    :param binary_dims: indices of dimensions sampled as Bernoulli variables with values -1.0 / +1.0
    :param iterations: CEM iterations (paper: 2)
    :param samples: samples per state and iteration (paper: 64)
    :param elites: best samples the distribution is refit to (QT-Opt: 6); ``1 <= elites <= samples``
    :param init_std: ``None`` (default): the first iteration samples the continuous dimensions
        uniformly on [-1, 1]; a positive float: from N(0, init_std^2), clipped
    :param min_std: floor on the refitted standard deviations, so the search never collapses to a
        point before the last iteration
    """

    def __init__(
        self,
        action_dim: int,
        binary_dims: Iterable[int] = (),
        iterations: int = 2,
        samples: int = 64,
        elites: int = 6,
        init_std: float | None = None,
        min_std: float = 0.01,
    ) -> None:
        self.action_dim = _check_int("action_dim", action_dim, 1)
        self.binary_dims = _check_binary_dims(binary_dims, self.action_dim)
        self.iterations = _check_int("iterations", iterations, 1)
        self.samples = _check_int("samples", samples, 1)
        self.elites = _check_int("elites", elites, 1)
        if self.elites > self.samples:
            raise ValueError(f"CEM: elites ({elites}) must not exceed samples ({samples})")
        if init_std is not None and not (
            isinstance(init_std, (int, float)) and math.isfinite(init_std) and init_std > 0
        ):
            raise ValueError(f"CEM: init_std must be None or a positive number, got {init_std!r}")
        if not (isinstance(min_std, (int, float)) and math.isfinite(min_std) and min_std >= 0):
            raise ValueError(f"CEM: min_std must be a non-negative number, got {min_std!r}")
        self.init_std = None if init_std is None else float(init_std)
        self.min_std = float(min_std)
        self.continuous_dims = tuple(
            d for d in range(self.action_dim) if d not in set(self.binary_dims)
        )
        self._index_cache: dict[str, torch.Tensor] = {}

    def _inverse_order(self, device: torch.device) -> torch.Tensor | None:
        """Index putting the sorted layout [continuous..., binary...] back in action order, or
        ``None`` when the two layouts coincide; cached per device."""
        order = self.continuous_dims + self.binary_dims
        if order == tuple(range(self.action_dim)):
            return None
        key = str(device)
        index = self._index_cache.get(key)
        if index is None:
            index = torch.argsort(torch.tensor(order)).to(device)
            self._index_cache[key] = index
        return index

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_index_cache"] = {}  # device tensors are not part of the settings
        return state

    def __repr__(self) -> str:
        return (
            f"CEM(action_dim={self.action_dim}, binary_dims={self.binary_dims}, "
            f"iterations={self.iterations}, samples={self.samples}, elites={self.elites}, "
            f"init_std={self.init_std}, min_std={self.min_std})"
        )

    @torch.no_grad()
    def optimize(
        self,
        score_fn: Callable[[torch.Tensor], torch.Tensor],
        batch_size: int,
        device: torch.device | str,
        generator: torch.Generator | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Maximise ``score_fn`` for ``batch_size`` states at once (no loop over states).

        ``score_fn`` is called exactly ``iterations`` times, each time with all samples of all
        states, under ``torch.no_grad()``. NaN scores rank below every number.

        :param score_fn: maps actions (B, S, A) to scores (B, S), e.g. the critic's
            :math:`\\psi(q(s_b, a_{bs}))` with the image trunk of each state computed once
        :param batch_size: number of states B
        :param device: device to sample on (where ``score_fn`` expects its input)
        :param generator: random source on ``device``; torch's global RNG when ``None``. The same
            seeded generator (and the same score_fn) gives the same result.
        :param dtype: floating dtype of the sampled actions
        :return: ``(actions, scores)``: best action per state (B, A), with binary dimensions
            exactly -1.0 or +1.0, and its score (B,)
        """
        if not callable(score_fn):
            raise ValueError(f"CEM.optimize: score_fn must be callable, got {score_fn!r}")
        batch = _check_int("batch_size", batch_size, 1)
        device = torch.device(device)
        _check_generator(generator, device)
        n_samples, n_elites, n_dims = self.samples, self.elites, self.action_dim
        n_cont, n_bin = len(self.continuous_dims), len(self.binary_dims)
        # samples are drawn in the "sorted" layout [continuous dims..., binary dims...] and put
        # back in the action layout by one index_select (none when binary dims come last, as in
        # BinGrasp)
        to_action_layout = self._inverse_order(device)

        mean = torch.zeros(batch, n_cont, device=device, dtype=dtype)
        std = torch.full_like(mean, 1.0 if self.init_std is None else self.init_std)
        prob = torch.full((batch, n_bin), 0.5, device=device, dtype=dtype)
        best_sorted = torch.zeros(batch, n_dims, device=device, dtype=dtype)
        best_scores: torch.Tensor | None = None
        best_rank: torch.Tensor | None = None

        for iteration in range(self.iterations):
            parts = []
            if n_cont:
                shape = (batch, n_samples, n_cont)
                if iteration == 0 and self.init_std is None:
                    # first iteration: uniform on the box [-1, 1]
                    cont = torch.rand(shape, generator=generator, device=device, dtype=dtype)
                    parts.append(cont.mul_(2.0).sub_(1.0))
                else:
                    # a = clip(mu + sigma * eps, -1, 1), eps ~ N(0, I)
                    eps = torch.randn(shape, generator=generator, device=device, dtype=dtype)
                    parts.append((mean.unsqueeze(1) + std.unsqueeze(1) * eps).clamp_(-1.0, 1.0))
            if n_bin:
                # b = +1 with probability p, else -1
                shape = (batch, n_samples, n_bin)
                u = torch.rand(shape, generator=generator, device=device, dtype=dtype)
                parts.append(torch.lt(u, prob.unsqueeze(1)).to(dtype).mul_(2.0).sub_(1.0))
            sorted_actions = parts[0] if len(parts) == 1 else torch.cat(parts, dim=2)
            if to_action_layout is None:
                actions = sorted_actions
            else:
                actions = sorted_actions.index_select(2, to_action_layout)

            scores = score_fn(actions)
            if not isinstance(scores, torch.Tensor) or scores.shape != (batch, n_samples):
                got = tuple(scores.shape) if isinstance(scores, torch.Tensor) else type(scores)
                raise ValueError(
                    f"CEM: score_fn must map actions {tuple(actions.shape)} to scores "
                    f"{(batch, n_samples)}, got {got}"
                )
            scores = scores.detach()
            rank = torch.nan_to_num(scores, nan=-math.inf)

            # elites: the n_elites best samples of each state, (B, E, A) sorted layout, best first
            top = rank.topk(n_elites, dim=1)
            index = top.indices.unsqueeze(2).expand(batch, n_elites, n_dims)
            elite = sorted_actions.gather(1, index)
            if n_cont:
                # refit mu, sigma to the elites (population std), sigma >= min_std
                elite_cont = elite[:, :, :n_cont]
                mean = elite_cont.mean(dim=1)
                centered = elite_cont - mean.unsqueeze(1)
                std = centered.square().mean(dim=1).sqrt().clamp_min(self.min_std)
            if n_bin:
                # refit p to the elite frequency of +1
                prob = (elite[:, :, n_cont:] > 0).to(dtype).mean(dim=1)

            # keep the best sample seen over all iterations
            it_rank = top.values[:, 0]
            it_score = scores.gather(1, top.indices[:, :1]).squeeze(1)
            it_action = elite[:, 0]
            if best_rank is None or best_scores is None:
                best_rank, best_scores, best_sorted = it_rank, it_score, it_action
            else:
                better = it_rank > best_rank
                best_rank = torch.where(better, it_rank, best_rank)
                best_scores = torch.where(better, it_score, best_scores)
                best_sorted = torch.where(better.unsqueeze(1), it_action, best_sorted)
        best_actions = best_sorted if to_action_layout is None else best_sorted[:, to_action_layout]
        assert best_scores is not None
        return best_actions, best_scores
