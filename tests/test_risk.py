"""Exact values and behaviour of the risk distortions in sb3_q2opt.risk."""

from __future__ import annotations

import math
import pickle

import cloudpickle
import pytest
import torch
from scipy.stats import norm as normal

from sb3_q2opt.risk import Distortion, distortion, quantile_weights

PAPER_SPECS = [
    "neutral",
    "cpw(0.71)",
    "wang(-0.75)",
    "wang(0.75)",
    "cvar(0.25)",
    "cvar(0.4)",
    "norm(3)",
    "pow(-2)",
]


def _at(spec: str, tau: float, generator: torch.Generator | None = None) -> float:
    return float(distortion(spec)(torch.tensor([tau], dtype=torch.float64), generator)[0])


# --- exact values at hand-computed points -------------------------------------------------------


def test_cpw_exact():
    # 0.3^0.71 / (0.3^0.71 + 0.7^0.71)^(1/0.71)
    assert _at("cpw(0.71)", 0.3) == pytest.approx(0.3283953426556303, abs=1e-14)
    expected = 0.8**2 / (0.8**2 + 0.2**2) ** 0.5
    assert _at("cpw(2)", 0.8) == pytest.approx(expected, abs=1e-14)


def test_wang_exact():
    assert _at("wang(-0.75)", 0.5) == pytest.approx(0.2266273523768682, abs=1e-13)  # Phi(-0.75)
    assert _at("wang(0.75)", 0.3) == pytest.approx(normal.cdf(normal.ppf(0.3) + 0.75), abs=1e-12)
    assert _at("wang(-0.75)", 0.9) == pytest.approx(0.7024816909854937, abs=1e-12)


def test_cvar_exact():
    assert _at("cvar(0.4)", 0.5) == pytest.approx(0.2, abs=1e-15)
    assert _at("cvar(0.25)", 0.8) == pytest.approx(0.2, abs=1e-15)


def test_pow_exact():
    assert _at("pow(-2)", 0.5) == pytest.approx(1 - 0.5 ** (1 / 3), abs=1e-15)  # 0.2062994740...
    assert _at("pow(-2)", 0.5) == pytest.approx(0.2062994740159002, abs=1e-15)
    assert _at("pow(2)", 0.5) == pytest.approx(0.5 ** (1 / 3), abs=1e-15)
    assert _at("pow(0.5)", 0.2) == pytest.approx(0.2 ** (1 / 1.5), abs=1e-15)


def test_norm_is_mean_with_tau_as_one_sample():
    taus = torch.tensor([0.1, 0.5, 0.9], dtype=torch.float64)
    g1 = torch.Generator().manual_seed(123)
    out = distortion("norm(3)")(taus, g1)
    g2 = torch.Generator().manual_seed(123)
    extra = torch.rand((3, 2), generator=g2, dtype=torch.float64)
    torch.testing.assert_close(out, (taus + extra.sum(-1)) / 3, rtol=0, atol=1e-15)


def test_norm_deterministic_given_generator_and_distribution():
    beta = distortion("norm(3)")
    taus = torch.rand(10_000, generator=torch.Generator().manual_seed(0))
    a = beta(taus, torch.Generator().manual_seed(7))
    b = beta(taus, torch.Generator().manual_seed(7))
    c = beta(taus, torch.Generator().manual_seed(8))
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    # beta(U) is the mean of 3 uniforms: mean 1/2, variance 1/36
    assert float(a.mean()) == pytest.approx(0.5, abs=0.01)
    assert float(a.var()) == pytest.approx(1 / 36, rel=0.05)
    assert float(distortion("norm(1)")(torch.tensor([0.37]))[0]) == pytest.approx(0.37)


def test_norm_uses_global_rng_without_generator():
    taus = torch.full((5,), 0.5)
    torch.manual_seed(3)
    a = distortion("norm(2)")(taus)
    torch.manual_seed(3)
    b = distortion("norm(2)")(taus)
    assert torch.equal(a, b)


# --- shape properties --------------------------------------------------------------------------


@pytest.mark.parametrize("spec", PAPER_SPECS + ["cpw(1.5)", "pow(0.5)", "wang(2)"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_range_monotone_endpoints_shape(spec, dtype):
    beta = distortion(spec)
    taus = torch.linspace(0, 1, 2001, dtype=dtype)
    gen = torch.Generator().manual_seed(0)
    out = beta(taus, gen)
    assert out.shape == taus.shape and out.dtype == dtype
    assert torch.isfinite(out).all()
    assert ((out >= 0) & (out <= 1)).all()
    if beta.kind != "norm":  # Norm is stochastic, not a monotone function of tau
        assert (torch.diff(out) >= 0).all()
        assert float(out[0]) == 0.0
        expected_end = beta.eta if beta.kind == "cvar" else 1.0
        assert float(out[-1]) == pytest.approx(expected_end, abs=1e-6)
    batch = torch.rand(4, 8, dtype=dtype, generator=gen)
    assert beta(batch, gen).shape == (4, 8)


def test_wang_gradient_finite_at_endpoints():
    taus = torch.tensor([0.0, 0.5, 1.0], requires_grad=True)
    distortion("wang(-0.75)")(taus).sum().backward()
    assert torch.isfinite(taus.grad).all()


@pytest.mark.parametrize(
    "spec, attitude",
    [
        ("wang(-0.75)", "averse"),
        ("pow(-2)", "averse"),
        ("cvar(0.4)", "averse"),
        ("cvar(0.25)", "averse"),
        ("wang(0.75)", "seeking"),
        ("pow(2)", "seeking"),
        ("cpw(0.71)", "mixed"),
        ("norm(3)", "mixed"),
        ("neutral", "neutral"),
        ("cvar(1)", "neutral"),
        ("wang(0)", "neutral"),
    ],
)
def test_risk_attitude_matches_beta_vs_identity(spec, attitude):
    beta = distortion(spec)
    assert beta.risk_attitude == attitude
    taus = torch.linspace(0.01, 0.99, 99, dtype=torch.float64)
    if attitude == "averse":
        assert (beta(taus) < taus).all()
    elif attitude == "seeking":
        assert (beta(taus) > taus).all()
    elif attitude == "neutral":
        assert beta.is_neutral
        torch.testing.assert_close(beta(taus), taus)


# --- parsing -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text, canonical",
    [
        ("neutral", "neutral"),
        ("NEUTRAL", "neutral"),
        (None, "neutral"),
        ("cpw(0.71)", "cpw(0.71)"),
        (" CPW ( 0.71 ) ", "cpw(0.71)"),
        ("Wang(-0.75)", "wang(-0.75)"),
        ("wang(.75)", "wang(0.75)"),
        ("cvar(0.4)", "cvar(0.4)"),
        ("norm(3)", "norm(3)"),
        ("norm(3.0)", "norm(3)"),
        ("pow(-2)", "pow(-2)"),
        ("pow(-2.0)", "pow(-2)"),
        ("wang(-0)", "wang(0)"),
    ],
)
def test_parse_canonical_round_trip(text, canonical):
    beta = distortion(text)
    assert beta.spec == canonical
    assert distortion(beta.spec).spec == canonical
    assert distortion(beta) is beta
    assert repr(beta) == f"Distortion({canonical!r})"
    assert distortion(text) == distortion(canonical)


@pytest.mark.parametrize(
    "spec",
    [
        "foo(1)",
        "cvar",
        "cvar()",
        "cvar(0)",
        "cvar(1.5)",
        "cvar(-0.4)",
        "cpw(0)",
        "cpw(-1)",
        "norm(0)",
        "norm(2.5)",
        "wang(abc)",
        "wang(nan)",
        "pow(inf)",
        "neutral(1)",
        "wang(0.75",
        "",
        42,
    ],
)
def test_bad_specs_raise_naming_the_spec(spec):
    with pytest.raises(ValueError) as info:
        distortion(spec)
    message = str(info.value)
    assert repr(spec) in message
    assert "cpw(0.71)" in message and "neutral" in message  # lists the valid forms


def test_is_neutral_identity_parameterisations():
    for spec in ["neutral", "cpw(1)", "wang(0)", "cvar(1)", "norm(1)", "pow(0)"]:
        assert distortion(spec).is_neutral, spec
    for spec in PAPER_SPECS[1:]:
        assert not distortion(spec).is_neutral, spec


# --- callables and pickling --------------------------------------------------------------------


def test_callable_is_wrapped_and_checked():
    beta = distortion(lambda t: t.pow(2))
    assert beta.spec is None and not beta.is_neutral and beta.risk_attitude == "unknown"
    torch.testing.assert_close(beta(torch.tensor([0.5, 0.2])), torch.tensor([0.25, 0.04]))
    with pytest.raises(ValueError, match="shape"):
        distortion(lambda t: t.mean())(torch.rand(4))
    with pytest.raises(ValueError, match="Tensor"):
        distortion("cvar(0.5)")([0.1, 0.2])


def test_callable_receives_generator_when_it_accepts_one():
    seen = []

    def fn(taus, generator=None):
        seen.append(generator)
        return taus

    gen = torch.Generator()
    distortion(fn)(torch.rand(2), gen)
    assert seen == [gen]


@pytest.mark.parametrize("spec", PAPER_SPECS)
def test_pickle_round_trip(spec):
    beta = distortion(spec)
    for module in (pickle, cloudpickle):
        clone = module.loads(module.dumps(beta))
        assert clone.spec == beta.spec
        taus = torch.rand(16, generator=torch.Generator().manual_seed(1))
        out_a = beta(taus, torch.Generator().manual_seed(2))
        out_b = clone(taus, torch.Generator().manual_seed(2))
        assert torch.equal(out_a, out_b)


def test_cloudpickle_callable():
    beta = distortion(lambda t: 0.5 * t)
    clone = cloudpickle.loads(cloudpickle.dumps(beta))
    torch.testing.assert_close(clone(torch.tensor([0.4])), torch.tensor([0.2]))


# --- quantile weights --------------------------------------------------------------------------


def test_quantile_weights_exact_values():
    assert torch.equal(quantile_weights("neutral", 7), torch.ones(7))
    assert torch.equal(quantile_weights(None, 3), torch.ones(3))
    # CVaR(0.4), n=10: beta(U) ~ U[0, 0.4): 4 bins of weight 10 * 0.1 / 0.4
    torch.testing.assert_close(
        quantile_weights("cvar(0.4)", 10), torch.tensor([2.5] * 4 + [0.0] * 6)
    )
    # CVaR(0.25), n=10: bins of 0.1 hold mass 0.4, 0.4, 0.2
    torch.testing.assert_close(
        quantile_weights("cvar(0.25)", 10), torch.tensor([4.0, 4.0, 2.0] + [0.0] * 7)
    )
    # Norm(2): triangular density on [0, 1]; CDF 2v^2 then 1 - 2(1-v)^2
    torch.testing.assert_close(quantile_weights("norm(2)", 4), torch.tensor([0.5, 1.5, 1.5, 0.5]))
    # Norm(3), first of 10 bins: P(S_3 <= 0.3) = 0.3^3 / 6 = 0.0045
    assert float(quantile_weights("norm(3)", 10)[0]) == pytest.approx(0.045, abs=1e-6)
    # Pow(-2): CDF of beta(U) is 1 - (1 - v)^3
    torch.testing.assert_close(
        quantile_weights("pow(-2)", 10)[:3], torch.tensor([2.71, 2.17, 1.69])
    )
    # Wang(-0.75): CDF Phi(Phi^-1(v) + 0.75)
    expected = [
        4 * (normal.cdf(normal.ppf((i + 1) / 4) + 0.75) - normal.cdf(normal.ppf(i / 4) + 0.75))
        for i in range(4)
    ]
    torch.testing.assert_close(
        quantile_weights("wang(-0.75)", 4), torch.tensor(expected, dtype=torch.float32)
    )


@pytest.mark.parametrize("spec", PAPER_SPECS + ["pow(2)", "cpw(3)"])
def test_quantile_weights_mean_one_nonnegative(spec):
    w = quantile_weights(spec, 100)
    assert w.shape == (100,) and w.dtype == torch.float32
    assert (w >= 0).all()
    assert float(w.mean()) == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("spec", ["cpw(0.71)", "wang(-0.75)", "pow(-2)", "cvar(0.25)", "norm(3)"])
def test_quantile_weights_match_grid_estimate_of_the_same_function(spec):
    beta = distortion(spec)

    def as_callable(taus, generator=None):
        return beta(taus, generator)

    exact = quantile_weights(spec, 20)
    grid = quantile_weights(as_callable, 20, grid_size=400_000)
    # Norm's grid estimate is a Monte Carlo one (random partner samples): looser tolerance
    tol = 0.02 if beta.kind == "norm" else 2e-3
    torch.testing.assert_close(grid, exact, rtol=0, atol=tol)


@pytest.mark.parametrize("spec", ["wang(-0.75)", "cpw(0.71)", "pow(-2)"])
def test_weighted_psi_is_the_distorted_expectation(spec):
    # quantile function of a known distribution: F^-1(t) = t^2 (on [0, 1])
    n = 200
    taus = (2 * torch.arange(1, n + 1, dtype=torch.float64) - 1) / (2 * n)
    q = taus.pow(2)
    psi = float((quantile_weights(spec, n).double() * q).mean())
    u = (torch.arange(1_000_000, dtype=torch.float64) + 0.5) / 1_000_000
    distorted = float(distortion(spec)(u).pow(2).mean())  # E[F^-1(beta(U))]
    assert psi == pytest.approx(distorted, abs=2e-3)
    assert abs(psi - float(q.mean())) > 0.01  # and it differs from the plain mean


def test_quantile_weights_bad_args():
    with pytest.raises(ValueError, match="n >= 1"):
        quantile_weights("neutral", 0)
    with pytest.raises(ValueError, match="n >= 1"):
        quantile_weights("neutral", 2.0)
    with pytest.raises(ValueError, match="outside"):
        quantile_weights(lambda t: 2 * t, 10, grid_size=1000)
    with pytest.raises(ValueError, match="bogus"):
        quantile_weights("bogus(1)", 10)


def test_distortion_class_is_exported():
    assert isinstance(distortion("cvar(0.4)"), Distortion)
    assert math.isclose(distortion("cvar(0.4)").eta, 0.4)


def test_norm_weights_large_eta_edgeworth_matches_exact(monkeypatch):
    from sb3_q2opt import risk

    exact = quantile_weights("norm(40)", 50)
    monkeypatch.setattr(risk, "_BATES_EXACT_MAX", 0)  # force the Edgeworth expansion
    approx = quantile_weights("norm(40)", 50)
    torch.testing.assert_close(approx, exact, rtol=0, atol=5e-3)
    monkeypatch.undo()
    big = quantile_weights("norm(500)", 100)  # fast path, symmetric around 1/2
    torch.testing.assert_close(big, big.flip(0), rtol=0, atol=1e-4)
    assert float(big.mean()) == pytest.approx(1.0, abs=1e-6)
