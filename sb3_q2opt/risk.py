r"""Risk distortion functions :math:`\beta(\tau; \eta)` for risk-sensitive Q2-Opt policies.

Q2F-Opt selects actions by :math:`\arg\max_a \psi(q(s, a, \beta(\tau)))` with
:math:`\tau \sim U[0, 1]` and :math:`\psi` the mean (Bodnar et al., *Quantile QT-Opt for
Risk-Aware Vision-Based Robotic Grasping*, section "Risk-Sensitive Policies", Table "risk
distortion metrics"); the distortions are those of Dabney et al. 2018, *Implicit Quantile
Networks for Distributional Reinforcement Learning* (IQN), section 3.1:

- CPW: :math:`\tau^\eta / (\tau^\eta + (1-\tau)^\eta)^{1/\eta}`, :math:`\eta > 0`;
- Wang: :math:`\Phi(\Phi^{-1}(\tau) + \eta)`, any real :math:`\eta`;
- CVaR: :math:`\eta \tau`, :math:`0 < \eta \le 1`;
- Norm: :math:`\frac{1}{\eta}\sum_{k=1}^{\eta} \tau_k`, :math:`\tau_k \sim U[0, 1]`, integer
  :math:`\eta \ge 1`;
- Pow: :math:`\tau^{1/(1+|\eta|)}` if :math:`\eta \ge 0`, else
  :math:`1 - (1-\tau)^{1/(1+|\eta|)}`, any real :math:`\eta`.

Risk attitude. Feeding :math:`\beta(\tau)` to the quantile function is the same as taking the
expectation under the distorted CDF :math:`\beta^{-1}(F(z))`. A distortion with
:math:`\beta(\tau) \le \tau` moves weight to the low quantiles (bad outcomes) and is
**risk-averse**: CVaR (:math:`\eta < 1`), Wang (:math:`\eta < 0`) and Pow (:math:`\eta < 0`).
One with :math:`\beta(\tau) \ge \tau` is **risk-seeking**: Wang (:math:`\eta > 0`) and Pow
(:math:`\eta > 0`). The paper (following IQN) calls the risk-averse ones "concave"; that holds for
the CDF distortion :math:`\beta^{-1}`, while :math:`\beta` itself is convex for Wang and Pow with
:math:`\eta < 0` (and linear for CVaR). CPW(0.71) (a model of human probability weighting) and
Norm(:math:`\eta > 1`) are neither: applied to :math:`\tau` they both shift weight from the two
tails to the middle of the distribution (see :func:`quantile_weights`). Identity parameterisations
(CPW(1), Wang(0), CVaR(1), Norm(1), Pow(0)) are neutral.

Norm: this implementation uses :math:`\tau` itself as one of the :math:`\eta` uniform samples and
draws the other :math:`\eta - 1` from the given ``torch.Generator`` (torch's global RNG when none
is given), so :math:`\beta(U)` for :math:`U \sim U[0, 1]` has exactly the distribution of the mean
of :math:`\eta` independent uniforms, and the result is reproducible given a seeded generator.
"""

from __future__ import annotations

import inspect
import math
import re
from collections.abc import Callable
from fractions import Fraction

import torch

__all__ = ["DISTORTION_NAMES", "Distortion", "distortion", "quantile_weights"]

#: Names accepted by :func:`distortion` (with a parameter in parentheses, except ``neutral``).
DISTORTION_NAMES = ("neutral", "cpw", "wang", "cvar", "norm", "pow")

_VALID_FORMS = (
    '"neutral" (or None), "cpw(eta)" with eta > 0, "wang(eta)" with any real eta, '
    '"cvar(eta)" with 0 < eta <= 1, "norm(eta)" with an integer eta >= 1, "pow(eta)" with any real '
    'eta (case-insensitive, spaces allowed, e.g. "cpw(0.71)", "wang(-0.75)", "cvar(0.4)", '
    '"norm(3)", "pow(-2)"), or a callable mapping a tensor of taus to a tensor of the same shape'
)

_SPEC_RE = re.compile(r"^\s*([a-z_]+)\s*(?:\(\s*([^()]*?)\s*\))?\s*$", re.IGNORECASE)


def _format_param(value: float) -> str:
    """Canonical, round-trip exact text for a parameter: ``2`` for 2.0, ``0.71`` for 0.71."""
    return str(int(value)) if float(value).is_integer() else repr(float(value))


def _bad_spec(spec: object, reason: str) -> ValueError:
    return ValueError(
        f"Invalid risk distortion spec {spec!r}: {reason}. Valid forms: {_VALID_FORMS}."
    )


class Distortion:
    r"""A risk distortion :math:`\beta: [0, 1] \to [0, 1]` acting element-wise on tensors of
    quantile levels. Build one with :func:`distortion`. Picklable (plain attributes; a wrapped
    callable is pickled as it is, e.g. by cloudpickle when SB3 saves a model).

    :param kind: one of :data:`DISTORTION_NAMES`, or ``"callable"``
    :param eta: the parameter :math:`\eta` (``None`` for ``neutral`` and callables)
    :param fn: the wrapped callable when ``kind == "callable"``
    """

    def __init__(
        self,
        kind: str,
        eta: float | None = None,
        fn: Callable[..., torch.Tensor] | None = None,
    ) -> None:
        self.kind = kind
        self.eta = eta
        self.fn = fn
        self._fn_takes_generator = False
        if fn is not None:
            try:
                params = inspect.signature(fn).parameters
                self._fn_takes_generator = "generator" in params or any(
                    p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()
                )
            except (TypeError, ValueError):  # builtins without a signature
                self._fn_takes_generator = False

    @property
    def spec(self) -> str | None:
        """Canonical spec string (e.g. ``"wang(-0.75)"``), or ``None`` for a wrapped callable."""
        if self.kind == "callable":
            return None
        if self.kind == "neutral":
            return "neutral"
        assert self.eta is not None
        return f"{self.kind}({_format_param(self.eta)})"

    @property
    def is_neutral(self) -> bool:
        r"""Whether :math:`\beta` is the identity (``neutral`` or an identity parameterisation such
        as ``cvar(1)``, ``wang(0)``, ``pow(0)``, ``cpw(1)``, ``norm(1)``); always ``False`` for a
        callable."""
        if self.kind == "neutral":
            return True
        identity_eta = {"cpw": 1.0, "wang": 0.0, "cvar": 1.0, "norm": 1.0, "pow": 0.0}
        return self.kind in identity_eta and self.eta == identity_eta[self.kind]

    @property
    def risk_attitude(self) -> str:
        r"""``"neutral"``, ``"averse"`` (:math:`\beta(\tau) \le \tau`), ``"seeking"``
        (:math:`\beta(\tau) \ge \tau`), ``"mixed"`` (CPW and Norm: neither everywhere) or
        ``"unknown"`` (callables)."""
        if self.is_neutral:
            return "neutral"
        if self.kind == "callable":
            return "unknown"
        if self.kind == "cvar":
            return "averse"
        if self.kind in ("wang", "pow"):
            assert self.eta is not None
            return "averse" if self.eta < 0 else "seeking"
        return "mixed"

    def __call__(
        self, taus: torch.Tensor, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        r"""Apply :math:`\beta` element-wise.

        :param taus: quantile levels in [0, 1], any shape, floating point
        :param generator: random source for the stochastic ``norm`` distortion (and passed to a
            wrapped callable that accepts ``generator``); torch's global RNG when ``None``
        :return: distorted levels, same shape, dtype and device as ``taus``
        """
        if not isinstance(taus, torch.Tensor):
            raise ValueError(
                f"Distortion {self!r} expects a torch.Tensor of taus, got {type(taus).__name__}"
            )
        if not taus.is_floating_point():
            raise ValueError(f"Distortion {self!r} expects floating-point taus, got {taus.dtype}")
        kind, eta = self.kind, self.eta
        if kind == "neutral":
            return taus
        if kind == "callable":
            assert self.fn is not None
            out = self.fn(taus, generator=generator) if self._fn_takes_generator else self.fn(taus)
            if not isinstance(out, torch.Tensor) or out.shape != taus.shape:
                got = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out)
                raise ValueError(
                    f"Risk distortion callable {self.fn!r} must return a tensor of the input's "
                    f"shape {tuple(taus.shape)}, got {got}"
                )
            return out
        assert eta is not None
        if kind == "cpw":
            # CPW: tau^eta / (tau^eta + (1 - tau)^eta)^(1/eta)
            t_eta = taus.pow(eta)
            return t_eta / (t_eta + (1.0 - taus).pow(eta)).pow(1.0 / eta)
        if kind == "wang":
            # Wang: Phi(Phi^-1(tau) + eta); tau clamped off {0, 1} so Phi^-1 stays finite (and its
            # gradient defined), the endpoints then put back exactly: beta(0) = 0, beta(1) = 1.
            eps = torch.finfo(taus.dtype).eps
            inner = torch.special.ndtri(taus.clamp(eps, 1.0 - eps)) + eta
            out = torch.special.ndtr(inner)
            out = torch.where(taus <= 0.0, torch.zeros_like(out), out)
            return torch.where(taus >= 1.0, torch.ones_like(out), out)
        if kind == "cvar":
            # CVaR: eta * tau
            return taus * eta
        if kind == "norm":
            # Norm: mean of eta uniforms, tau being one of them, the other eta - 1 from `generator`
            k = int(eta)
            if k == 1:
                return taus
            extra = torch.rand(
                (*taus.shape, k - 1), generator=generator, dtype=taus.dtype, device=taus.device
            )
            return (taus + extra.sum(dim=-1)) / k
        if kind == "pow":
            # Pow: tau^(1/(1+|eta|)) for eta >= 0, 1 - (1 - tau)^(1/(1+|eta|)) for eta < 0
            exponent = 1.0 / (1.0 + abs(eta))
            if eta >= 0:
                return taus.pow(exponent)
            return 1.0 - (1.0 - taus).pow(exponent)
        raise AssertionError(f"unknown distortion kind {kind!r}")  # pragma: no cover

    def inverse(self, values: torch.Tensor) -> torch.Tensor | None:
        r"""Exact inverse :math:`\beta^{-1}` (the CDF of :math:`\beta(U)`, :math:`U \sim U[0, 1]`)
        where it has a closed form or a monotone numerical inversion; ``None`` otherwise.

        Computed in float64. Used by :func:`quantile_weights`.

        :param values: points in [0, 1]
        :return: :math:`P(\beta(U) \le v)` for each ``v``, or ``None``
        """
        v = values.to(torch.float64).clamp(0.0, 1.0)
        kind, eta = self.kind, self.eta
        if self.is_neutral:
            return v
        if kind == "cvar":
            assert eta is not None
            return (v / eta).clamp(max=1.0)
        if kind == "wang":
            assert eta is not None
            out = torch.special.ndtr(torch.special.ndtri(v) - eta)
            return torch.where(v <= 0, torch.zeros_like(out), torch.where(v >= 1, 1.0, out))
        if kind == "pow":
            assert eta is not None
            if eta >= 0:
                return v.pow(1.0 + eta)
            return 1.0 - (1.0 - v).pow(1.0 + abs(eta))
        if kind == "cpw":
            grid = torch.linspace(0.0, 1.0, 100_001, dtype=torch.float64)
            if not bool((torch.diff(self(grid)) >= 0).all()):
                return None  # CPW is not monotone for small eta (about < 0.28)
            return _bisect_inverse(self, v)
        if kind == "norm":
            assert eta is not None
            return _bates_cdf(int(eta), v)
        return None

    def __repr__(self) -> str:
        if self.kind == "callable":
            return f"Distortion({self.fn!r})"
        return f"Distortion({self.spec!r})"

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Distortion):
            return NotImplemented
        if self.kind == "callable" or other.kind == "callable":
            return self.kind == other.kind and self.fn is other.fn
        return self.spec == other.spec

    def __hash__(self) -> int:
        return hash((self.kind, self.eta, id(self.fn) if self.fn is not None else None))


def _bisect_inverse(beta: Distortion, v: torch.Tensor, iterations: int = 80) -> torch.Tensor:
    """Vectorised bisection for a continuous, non-decreasing ``beta`` on [0, 1] (float64):
    returns the smallest tau with ``beta(tau) >= v`` to within 2^-80."""
    lo = torch.zeros_like(v)
    hi = torch.ones_like(v)
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        below = beta(mid) < v
        lo = torch.where(below, mid, lo)
        hi = torch.where(below, hi, mid)
    return hi


#: Largest Norm eta whose Bates CDF is evaluated exactly; above it, an Edgeworth expansion.
_BATES_EXACT_MAX = 64


def _bates_cdf(k: int, v: torch.Tensor) -> torch.Tensor:
    """CDF of the mean of ``k`` independent U[0, 1] variables (Bates distribution) at ``v``.

    For ``k <= 64``: the Irwin-Hall formula P(S <= x) = 1/k! * sum_{j <= floor(x)} (-1)^j C(k, j)
    (x - j)^k evaluated in exact rational arithmetic (no cancellation error), then rounded to
    float64. For larger ``k`` (where that gets slow): the Edgeworth expansion around the normal
    limit N(1/2, 1/(12k)) with the excess kurtosis -6/(5k) (the skewness is 0),
    F(z) = Phi(z) - phi(z) * kurt / 24 * (z^3 - 3z), accurate to O(1/k^2)."""
    if k > _BATES_EXACT_MAX:
        x = v.to(torch.float64)
        z = (x - 0.5) * math.sqrt(12.0 * k)
        kurt = -6.0 / (5.0 * k)
        pdf = torch.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi)
        cdf = torch.special.ndtr(z) - pdf * kurt / 24.0 * (z.pow(3) - 3.0 * z)
        cdf = torch.where(x <= 0, 0.0, torch.where(x >= 1, 1.0, cdf))
        return cdf.clamp(0.0, 1.0)
    out = []
    for value in v.flatten().tolist():
        x = Fraction(value) * k  # exact: value is a float64
        total = Fraction(0)
        for j in range(0, min(math.floor(x), k) + 1):
            total += (-1) ** j * math.comb(k, j) * (x - j) ** k
        out.append(float(total / math.factorial(k)))
    return torch.tensor(out, dtype=torch.float64).reshape(v.shape).clamp(0.0, 1.0)


def distortion(spec: str | Callable[..., torch.Tensor] | Distortion | None) -> Distortion:
    """Build a :class:`Distortion` from the paper's notation or a callable.

    :param spec: ``None`` or ``"neutral"``; ``"cpw(eta)"``, ``"wang(eta)"``, ``"cvar(eta)"``,
        ``"norm(eta)"``, ``"pow(eta)"`` (case-insensitive, spaces allowed); a callable
        ``f(taus) -> Tensor`` (optionally ``f(taus, generator=...)``) returning a tensor of the
        input's shape (checked on every call); or a :class:`Distortion` (returned as is)
    :return: the distortion
    :raises ValueError: on an unknown name, a missing or malformed parameter, or a parameter
        outside its domain (CPW: eta > 0; CVaR: 0 < eta <= 1; Norm: integer eta >= 1), naming the
        spec and listing the valid forms
    """
    if spec is None:
        return Distortion("neutral")
    if isinstance(spec, Distortion):
        return spec
    if not isinstance(spec, str):
        if callable(spec):
            return Distortion("callable", fn=spec)
        raise _bad_spec(spec, f"expected a string, a callable or None, got {type(spec).__name__}")
    match = _SPEC_RE.match(spec)
    if match is None:
        raise _bad_spec(spec, "cannot parse it")
    name, param = match.group(1).lower(), match.group(2)
    if name not in DISTORTION_NAMES:
        raise _bad_spec(spec, f"unknown distortion {name!r}")
    if name == "neutral":
        if param:
            raise _bad_spec(spec, "'neutral' takes no parameter")
        return Distortion("neutral")
    if param is None or param == "":
        raise _bad_spec(spec, f"{name!r} needs a parameter eta in parentheses")
    try:
        eta = float(param)
    except ValueError:
        raise _bad_spec(spec, f"parameter {param!r} is not a number") from None
    if not math.isfinite(eta):
        raise _bad_spec(spec, f"parameter {param!r} must be finite")
    if name == "cpw" and not eta > 0:
        raise _bad_spec(spec, f"CPW needs eta > 0, got {_format_param(eta)}")
    if name == "cvar" and not 0 < eta <= 1:
        raise _bad_spec(spec, f"CVaR needs 0 < eta <= 1, got {_format_param(eta)}")
    if name == "norm" and not (eta.is_integer() and eta >= 1):
        raise _bad_spec(spec, f"Norm needs an integer eta >= 1, got {_format_param(eta)}")
    return Distortion(name, eta=eta + 0.0)  # + 0.0 turns -0.0 into 0.0


def quantile_weights(
    spec: str | Callable[..., torch.Tensor] | Distortion | None,
    n: int,
    grid_size: int = 1_000_000,
) -> torch.Tensor:
    r"""Weights :math:`w_i` (mean 1) such that :math:`\psi(q) = \frac{1}{n}\sum_i w_i q_i` is the
    distorted expectation :math:`E_{U \sim U[0,1]}[F^{-1}(\beta(U))]` for Q2R-Opt's fixed quantile
    midpoints :math:`\tau_i = (2i - 1) / (2n)` (paper, "Risk-Sensitive Policies": weighted
    average over the quantiles).

    Quantile output :math:`i` stands for :math:`F^{-1}` on the bin :math:`[(i-1)/n, i/n)`, so
    :math:`w_i = n \cdot P(\beta(U) \in [(i-1)/n, i/n))`. Computed exactly from
    :math:`\beta^{-1}` (:meth:`Distortion.inverse`: closed forms for CVaR, Wang, Pow; bisection for
    CPW; the Bates CDF in rational arithmetic for Norm). For a callable (or a non-monotone CPW) it
    is estimated on a deterministic grid of ``grid_size`` midpoints :math:`u_k = (k + 1/2)/M`
    (callables that accept ``generator`` get a fixed-seed one), then renormalised to mean 1.
    ``neutral`` gives all ones.

    :param spec: anything :func:`distortion` accepts
    :param n: number of quantile midpoints (>= 1)
    :param grid_size: grid size for the fallback estimate
    :return: float32 tensor of shape ``(n,)``
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"quantile_weights needs an integer n >= 1, got {n!r}")
    if isinstance(grid_size, bool) or not isinstance(grid_size, int) or grid_size < n:
        raise ValueError(f"quantile_weights needs an integer grid_size >= n, got {grid_size!r}")
    beta = distortion(spec)
    edges = torch.arange(n + 1, dtype=torch.float64) / n
    cdf = beta.inverse(edges)
    if cdf is not None:
        cdf = torch.cummax(cdf, dim=0).values  # guard against rounding
        weights = n * torch.diff(cdf)
    else:
        u = (torch.arange(grid_size, dtype=torch.float64) + 0.5) / grid_size
        gen = torch.Generator().manual_seed(0)
        values = beta(u, generator=gen).to(torch.float64)
        if not bool(((values >= 0) & (values <= 1)).all()):
            raise ValueError(f"Risk distortion {beta!r} returned values outside [0, 1]")
        bins = (values * n).floor().clamp(0, n - 1).long()
        weights = torch.bincount(bins, minlength=n).to(torch.float64) * n / grid_size
    weights = weights * (n / weights.sum())
    return weights.to(torch.float32)
