"""Shapley credit on hand-made games: the axioms, known values, Monte Carlo accuracy, factorisation."""

import pytest
import torch

from marlcc.trainer import shapley

E = 3


def additive_game(a: torch.Tensor):
    """v(S) = sum_{i in S} a_i: the Shapley value is a."""
    return lambda c: (c.double() * a).sum(-1)


def pairwise_game(a: torch.Tensor, b: torch.Tensor):
    """v(S) = sum_{i in S} a_i + sum_{i<j in S} b_ij: phi_i = a_i + sum_j b_ij / 2."""
    def v(c):
        x = c.double()
        return (x * a).sum(-1) + 0.5 * torch.einsum("eci,ij,ecj->ec", x, b, x)
    return v


def nonlinear_game(w: torch.Tensor, synergy: torch.Tensor):
    """A smooth non-linear game: saturating total weight plus pairwise synergy."""
    def v(c):
        x = c.double()
        total = (x * w).sum(-1)
        return 4.0 * torch.tanh(total / 3.0) + 0.5 * torch.einsum("eci,ij,ecj->ec", x, synergy, x)
    return v


def glove_game(c):
    """Agent 0 holds a left glove, agents 1 and 2 right gloves; a pair is worth 1."""
    left = c[..., 0].double()
    right = c[..., 1:3].double().sum(-1)
    return torch.minimum(left, right)


def random_pairwise(n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(n, generator=g, dtype=torch.float64)
    b = torch.randn(n, n, generator=g, dtype=torch.float64)
    b = torch.triu(b, 1) + torch.triu(b, 1).T
    return a, b


def exact(game, n: int) -> torch.Tensor:
    return shapley.shapley_from_game(game, shapley.plan_exact(E, n))


def mc(game, n: int, k: int = 100, seed: int = 0) -> torch.Tensor:
    plan = shapley.plan_monte_carlo(E, n, k, generator=torch.Generator().manual_seed(seed))
    return shapley.shapley_from_game(game, plan)


def test_glove_game_known_values():
    phi = exact(glove_game, 3)
    assert torch.allclose(phi, torch.tensor([2 / 3, 1 / 6, 1 / 6], dtype=torch.float64).expand(E, 3))


@pytest.mark.parametrize("n", [2, 5, 8])
def test_exact_pairwise_game_closed_form(n):
    a, b = random_pairwise(n, seed=n)
    expected = a + b.sum(1) / 2
    assert torch.allclose(exact(pairwise_game(a, b), n), expected.expand(E, n), atol=1e-10)


@pytest.mark.parametrize("method", ["exact", "mc", "factorised"])
def test_efficiency(method):
    n = 7
    w, syn = random_pairwise(n, seed=3)
    game = nonlinear_game(w, syn)
    plan = shapley.make_plan(method, E, n, samples=20, generator=torch.Generator().manual_seed(1))
    phi = shapley.shapley_from_game(game, plan)
    full = game(torch.ones(E, 1, n, dtype=torch.bool))[:, 0]
    empty = game(torch.zeros(E, 1, n, dtype=torch.bool))[:, 0]
    assert torch.allclose(phi.sum(1), full - empty, atol=1e-9)


def test_symmetry():
    n = 6
    # agents 1 and 4 are interchangeable: equal weights and synergies with everyone else
    w = torch.tensor([1.0, 2.0, -0.5, 0.3, 2.0, 0.7], dtype=torch.float64)
    syn = torch.zeros(n, n, dtype=torch.float64)
    for j, s in [(0, 0.4), (2, -0.3), (3, 1.1), (5, 0.2)]:
        syn[1, j] = syn[j, 1] = syn[4, j] = syn[j, 4] = s
    syn[1, 4] = syn[4, 1] = 0.9
    syn[0, 2] = syn[2, 0] = 0.5
    phi = exact(nonlinear_game(w, syn), n)
    assert torch.allclose(phi[:, 1], phi[:, 4], atol=1e-12)
    assert not torch.allclose(phi[:, 1], phi[:, 0])


@pytest.mark.parametrize("method", ["exact", "mc"])
def test_dummy_player(method):
    n = 6
    w, syn = random_pairwise(n, seed=5)
    w[2] = 0.0
    syn[2, :] = syn[:, 2] = 0.0  # agent 2 never changes any coalition's value
    plan = shapley.make_plan(method, E, n, samples=30, generator=torch.Generator().manual_seed(2))
    phi = shapley.shapley_from_game(nonlinear_game(w, syn), plan)
    assert torch.allclose(phi[:, 2], torch.zeros(E, dtype=torch.float64), atol=1e-12)
    assert phi[:, [0, 1, 3, 4, 5]].abs().min() > 1e-6


def test_additivity():
    n = 5
    g1 = nonlinear_game(*random_pairwise(n, seed=7))
    g2 = nonlinear_game(*random_pairwise(n, seed=8))
    both = exact(lambda c: g1(c) + g2(c), n)
    assert torch.allclose(both, exact(g1, n) + exact(g2, n), atol=1e-12)


def test_monte_carlo_within_5_percent_of_exact_at_k100_n8():
    n = 8
    w, syn = random_pairwise(n, seed=11)
    game = nonlinear_game(w, syn)
    phi_exact = exact(game, n)
    phi_mc = mc(game, n, k=100, seed=0)
    rel = (phi_mc - phi_exact).norm(dim=1) / phi_exact.norm(dim=1)
    assert rel.max() < 0.05, rel
    # and it is a real estimate: far from exact with a single permutation
    rel_1 = (mc(game, n, k=1, seed=0) - phi_exact).norm(dim=1) / phi_exact.norm(dim=1)
    assert rel_1.max() > 0.05


def test_monte_carlo_converges_to_exact():
    n = 6
    game = nonlinear_game(*random_pairwise(n, seed=4))
    phi_exact = exact(game, n)
    errors = [(mc(game, n, k=k, seed=3) - phi_exact).norm() for k in (10, 1000)]
    assert errors[1] < errors[0] / 3


def test_factorised_is_exact_for_neighbourhood_local_games():
    n, m = 10, 3  # a ring where each agent interacts with its two neighbours only
    a, _ = random_pairwise(n, seed=9)
    b = torch.zeros(n, n, dtype=torch.float64)
    g = torch.Generator().manual_seed(10)
    for i in range(n):
        b[i, (i + 1) % n] = b[(i + 1) % n, i] = torch.randn(1, generator=g, dtype=torch.float64).item()
    game = pairwise_game(a, b)
    plan = shapley.plan_factorised(shapley.index_neighbourhoods(E, n, m), n)
    assert plan.coalitions.shape == (E, 2 + n * 2**m, n)
    assert torch.allclose(shapley.shapley_from_game(game, plan), exact(game, n), atol=1e-10)


def test_factorised_padding_slot_is_a_dummy():
    n = 4
    a, b = random_pairwise(n, seed=12)
    hood = torch.tensor([[0, 1, 2, 3, -1], [1, 0, 2, 3, -1], [2, 0, 1, 3, -1], [3, 0, 1, 2, -1]]).expand(E, -1, -1)
    phi = shapley.shapley_from_game(pairwise_game(a, b), shapley.plan_factorised(hood, n))
    assert torch.allclose(phi, exact(pairwise_game(a, b), n), atol=1e-10)


def test_auto_method_and_bad_inputs():
    assert shapley.resolve_method("auto", 5) == "exact"
    assert shapley.resolve_method("auto", 20) == "mc"
    assert shapley.resolve_method("auto", 100) == "factorised"
    with pytest.raises(ValueError, match="unknown Shapley method 'nope'"):
        shapley.resolve_method("nope", 3)
    with pytest.raises(ValueError, match="2\\^20 coalitions"):
        shapley.plan_exact(1, 20)
    plan = shapley.plan_exact(2, 3)
    with pytest.raises(ValueError, match="expected \\(2, 8\\)"):
        plan.credit(torch.zeros(2, 7))
    with pytest.raises(ValueError, match="must be agent i itself"):
        shapley.plan_factorised(torch.tensor([[[1, 0], [0, 1]]]), 2)
