"""K critics that act as one: ``Q2Opt(..., policy_kwargs={"n_critics": K})``.

Each member is a whole :class:`~sb3_q2opt.policies.QuantileCritic` (its own image trunk, its own
initialisation) with its own targets θ̄1, θ̄2; :class:`~sb3_q2opt.Q2Opt` trains them in turn,
one member per gradient step, each towards its own Bellman targets, so that a K-critic run costs
the gradient steps of a one-critic run. The policy acts by CEM on the mean of the members'
scores ψ, as a deep ensemble averages its members' predictions (Lakshminarayanan et al. 2017,
"Simple and Scalable Predictive Uncertainty Estimation using Deep Ensembles"); docs/results.md
1z measured why: five Q2F-Opt critics of five seeds act better together than any one alone.
The paper's agent has one critic (``n_critics=1``, the default).

:func:`ensemble_of` builds such a model from saved ones: a snapshot ensemble of one run's
checkpoints (Huang et al. 2017, "Snapshot Ensembles: Train 1, Get M for Free"; docs/results.md
1ab), or the final models of several runs. It saves and loads as any ``Q2Opt`` model.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch as th
from torch import nn

if TYPE_CHECKING:
    from sb3_q2opt.q2opt import Q2Opt

__all__ = ["CriticEnsemble", "checkpoint_files", "embed_dim", "ensemble_of", "member"]

#: SB3's ``CheckpointCallback`` names a saved model ``<prefix>_<env steps>_steps.zip``.
_CHECKPOINT = re.compile(r"^(?P<prefix>.+)_(?P<steps>\d+)_steps\.zip$")
#: The networks of a policy, each member's kept with its own.
_NETWORKS = ("critic", "critic_target1", "critic_target2")


class CriticEnsemble(nn.Module):
    """
    The critic protocol of :mod:`sb3_q2opt.selector` over K critics of one variant: the state
    embedding is the members' side by side, and the raw output is the one whose score ψ is the
    mean of theirs. Distributional variants: the mean of the members' quantiles at the same τ
    (ψ is linear in them, risk weights and distorted τ included); QT-Opt: the logit of the mean
    success probability.

    :param critics: the members (at least one), all of one variant, output size and action shape
    :raises ValueError: no members, or members that differ in any of those
    """

    def __init__(self, critics: list[nn.Module]) -> None:
        super().__init__()
        if not critics:
            raise ValueError("a CriticEnsemble needs at least one critic")
        kinds = {(c.variant, c.n_quantiles, tuple(c.action_space.shape)) for c in critics}
        if len(kinds) > 1:
            raise ValueError(
                f"the critics of an ensemble differ in (variant, outputs, action shape): {kinds}"
            )
        self.members = nn.ModuleList(critics)
        self.sizes = [embed_dim(c) for c in critics]

    @property
    def variant(self) -> str:
        return self.members[0].variant

    @property
    def n_quantiles(self) -> int:
        return self.members[0].n_quantiles

    def __len__(self) -> int:
        return len(self.members)

    def embed_state(self, obs: Any) -> th.Tensor:
        """Every member's z(s) side by side, (B, Σ hidden_dim)."""
        return th.cat([m.embed_state(obs) for m in self.members], dim=-1)

    def quantiles(
        self, state_emb: th.Tensor, actions: th.Tensor, taus: th.Tensor | None = None
    ) -> th.Tensor:
        """Raw outputs (B, S, K) whose ψ is the mean of the members' ψ (see the class)."""
        parts = state_emb.split(self.sizes, dim=-1)
        pairs = zip(self.members, parts, strict=True)
        raw = th.stack([m.quantiles(z, actions, taus) for m, z in pairs])
        if self.variant == "qtopt":
            return th.logit(th.sigmoid(raw).mean(dim=0), eps=1e-6)
        return raw.mean(dim=0)

    def set_training_mode(self, mode: bool) -> None:
        """SB3's name for ``train(mode)`` (which reaches every member)."""
        self.train(mode)


def embed_dim(critic: nn.Module) -> int:
    """The width of ``critic.embed_state``'s output (an ensemble's: its members' summed)."""
    if isinstance(critic, CriticEnsemble):
        return sum(critic.sizes)
    return int(critic.state_proj.out_features)


def member(critic: nn.Module, k: int) -> nn.Module:
    """Member ``k`` of an ensemble; a single critic is its own member 0."""
    if isinstance(critic, CriticEnsemble):
        return critic.members[k]
    if k != 0:
        raise IndexError(f"a single critic has only member 0, not {k}")
    return critic


def checkpoint_files(
    folder: str | Path, start: int = 0, prefix: str | None = None
) -> list[tuple[int, Path]]:
    """(env steps, path) of the models SB3's ``CheckpointCallback`` saved in ``folder``
    (``<prefix>_<steps>_steps.zip``; its replay buffers are left out), from ``start`` env steps
    on, in order of env steps.

    :param prefix: the callback's ``name_prefix`` (SB3's default ``rl_model``, ``q2opt train``'s
        ``q2opt``); None: whichever the folder holds
    :raises ValueError: ``prefix=None`` and checkpoints of more than one prefix in ``folder``
    """
    found: dict[str, list[tuple[int, Path]]] = {}
    for path in Path(folder).glob("*_steps.zip"):
        match = _CHECKPOINT.match(path.name)
        if match and prefix in (None, match["prefix"]) and int(match["steps"]) >= start:
            found.setdefault(match["prefix"], []).append((int(match["steps"]), path))
    if len(found) > 1:
        raise ValueError(
            f"{folder} holds checkpoints of several runs (prefixes {', '.join(sorted(found))}): "
            "name one"
        )
    return sorted(next(iter(found.values()), []))


def ensemble_of(paths: Sequence[str | Path], device: th.device | str = "auto") -> Q2Opt:
    """
    One model whose policy acts on the mean ψ of every critic saved at ``paths``: the model at
    ``paths[-1]`` (its settings, env info, step counts and CEM seed) with
    ``policy_kwargs["n_critics"]`` set to the number of critics, each member holding one saved
    critic's θ, θ̄1 and θ̄2 (a K-critic model brings its K members). It acts as
    :class:`CriticEnsemble` of the saved acting critics does, action for action, and
    ``save`` / ``Q2Opt.load`` / ``q2opt eval`` take it as they take any model. Training it
    further goes on as a K-critic run, with fresh Adam moments.

    :param paths: at least two saved models of one variant, spaces and network
    :param device: where the result lives (the saved models are read on the CPU)
    :raises ValueError: fewer than two paths; a file that does not load; models of another
        variant, number of outputs,
        action shape, observation or action space, acting critic (``CEMConfig.acting_critic``)
        or network than ``paths[-1]``
    """
    from sb3_q2opt.q2opt import Q2Opt  # here: the policies that Q2Opt builds import this module

    paths = [Path(p) for p in paths]
    if len(paths) < 2:
        raise ValueError(f"an ensemble needs at least two saved models, got {len(paths)}")
    models = [_load(Q2Opt, path, "cpu") for path in paths[:-1]]
    base = _load(Q2Opt, paths[-1], device)
    sources: list[tuple[Path, dict[str, nn.Module]]] = []
    for path, model in zip(paths, [*models, base], strict=True):
        _check_joins(path, model, paths[-1], base)
        for k in range(model.policy.n_critics):
            nets = {name: member(getattr(model.policy, name), k) for name in _NETWORKS}
            sources.append((path, nets))
    try:
        CriticEnsemble([nets["critic"] for _, nets in sources])
    except ValueError as err:
        names = ", ".join(path.name for path in paths)
        raise ValueError(f"{names} cannot join an ensemble with one another: {err}") from None
    base.policy_kwargs = {**base.policy_kwargs, "n_critics": len(sources)}
    base._setup_model()  # the policy (and what binds to it) rebuilt with a member per critic
    for k, (path, nets) in enumerate(sources):
        for name, net in nets.items():
            try:
                getattr(base.policy, name).members[k].load_state_dict(net.state_dict())
            except RuntimeError:
                raise ValueError(
                    f"{path.name} has another network than {paths[-1].name} ({name})"
                ) from None
    return base


def _load(cls: type[Q2Opt], path: Path, device: th.device | str) -> Q2Opt:
    """``cls.load``, its failure one line that names the file."""
    try:
        return cls.load(path, device=device)
    except Exception as exc:  # noqa: BLE001 - a missing, damaged or foreign file
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise ValueError(f"cannot load {path}: {first.removeprefix('Error: ')}") from None


def _check_joins(path: Path, model: Q2Opt, base_path: Path, base: Q2Opt) -> None:
    """The settings a member must share with the model it joins, beyond what
    :class:`CriticEnsemble` checks."""
    for what in ("observation_space", "action_space"):
        if getattr(model, what) != getattr(base, what):
            raise ValueError(
                f"{path.name} has another {what.replace('_', ' ')} than {base_path.name}: "
                f"{getattr(model, what)} against {getattr(base, what)}"
            )
    theirs, ours = model.policy.cem_config.acting_critic, base.policy.cem_config.acting_critic
    if theirs != ours:
        raise ValueError(
            f"{path.name} acts with acting_critic={theirs!r}, {base_path.name} with {ours!r}"
        )
