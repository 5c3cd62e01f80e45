"""EDAQChain, the continuous EDA_Q: its Gaussian chain, its adaptation, its boundary.

The shared strategy suite (tests/test_strategies.py) runs it too; these are
the checks of what is its own: the chain's conditionals reproduce the
covariance blocks they are built from and nothing else (the Markov
property), whitening inverts sampling, the step size grows on a slope and
stays bounded at a boundary optimum only with the boundary penalty, the
covariance learns an ill-conditioned quadratic, and the chain model beats
the discrete one on a chain problem.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from edaq_jax.search.fused import init_run, run_generations
from edaq_jax.strategies import EDAQ, EDAQChain, GaussianEDA
from edaq_jax.strategies.edaq_chain import _chain_factors, _chain_map, _chain_whiten
from edaq_jax.strategies.synthetic import SyntheticProblem

# float64 linear algebra on 6 x 6 blocks: a few hundred roundings of 1e-16.
_LINALG_TOLERANCE = 1e-10


def _random_blocks(rng: np.random.Generator, nm: int, nq: int) -> tuple[np.ndarray, np.ndarray]:
    """The chain blocks of a random positive definite (nm nq)^2 covariance."""
    a = rng.normal(size=(nm * nq, nm * nq))
    full = a @ a.T + nm * nq * np.eye(nm * nq)
    blocks = full.reshape(nm, nq, nm, nq)
    diag = np.stack([blocks[i, :, i, :] for i in range(nm)])
    nxt = np.stack([blocks[i + 1, :, i, :] for i in range(nm - 1)])
    return diag, nxt


def _chain_matrix(chol, regression) -> np.ndarray:
    """The (D, D) matrix of the ancestral map z -> y, column by column."""
    nm, nq = chol.shape[0], chol.shape[1]
    basis = jnp.eye(nm * nq, dtype=chol.dtype).reshape(nm * nq, nm, nq)
    return np.asarray(_chain_map(chol, regression, basis)).reshape(nm * nq, nm * nq).T


def test_chain_reproduces_its_blocks_and_is_markov(x64):
    rng = np.random.default_rng(3)
    nm, nq = 4, 3
    diag, nxt = _random_blocks(rng, nm, nq)
    chol, regression = _chain_factors(jnp.asarray(diag), jnp.asarray(nxt))
    m = _chain_matrix(chol, regression)
    cov = (m @ m.T).reshape(nm, nq, nm, nq)
    scale = np.abs(diag).max()
    # The jitter of _cholesky (1e-6 of the mean variance) is the only change.
    tol = 2e-6 * scale
    for i in range(nm):
        np.testing.assert_allclose(cov[i, :, i, :], diag[i], atol=tol)
    for i in range(nm - 1):
        np.testing.assert_allclose(cov[i + 1, :, i, :], nxt[i], atol=tol)
    # Pose i + 2 is independent of pose i given pose i + 1: the precision is
    # block tridiagonal.
    precision = np.linalg.inv(cov.reshape(nm * nq, nm * nq)).reshape(nm, nq, nm, nq)
    assert np.abs(precision[0, :, 2, :]).max() < _LINALG_TOLERANCE * np.abs(precision).max()
    assert np.abs(precision[0, :, 1, :]).max() > 1e-3 * np.abs(precision).max()


def test_whitening_inverts_sampling(x64):
    rng = np.random.default_rng(4)
    diag, nxt = _random_blocks(rng, 3, 6)
    chol, regression = _chain_factors(jnp.asarray(diag), jnp.asarray(nxt))
    z = jnp.asarray(rng.normal(size=(3, 6)))
    y = _chain_map(chol, regression, z)
    np.testing.assert_allclose(_chain_whiten(chol, regression, y), z, atol=_LINALG_TOLERANCE)


@dataclasses.dataclass(frozen=True)
class _Quadratic:
    """sum_k s_k (x_k - c_k)^2 on a box, shape (Nm, Nq); optionally linear."""

    lower: np.ndarray
    upper: np.ndarray
    scales: np.ndarray
    centre: np.ndarray
    linear: bool = False

    def population_cost_and_aux(self, batch):
        x = jnp.asarray(batch)
        d = x - jnp.asarray(self.centre, dtype=x.dtype)
        s = jnp.asarray(self.scales, dtype=x.dtype)
        terms = s * d if self.linear else s * d**2
        return jnp.sum(terms, axis=(-2, -1)), {}

    def evaluate(self, key_poses):
        return {"cost": float(self.population_cost_and_aux(jnp.asarray(key_poses)[None])[0][0])}


def _run(strategy, problem, seed: int, generations: int, **params):
    p = strategy.default_params()
    p = dataclasses.replace(
        p, **{k: jnp.asarray(v, dtype=p.gamma.dtype) for k, v in params.items()}
    )
    carry = init_run(strategy, problem, jax.random.key(seed), p)
    carry, history = jax.jit(lambda c: run_generations(strategy, problem, c, p, generations))(carry)
    return carry.state, history


def test_step_size_grows_on_a_slope():
    """Cumulative step-size adaptation: on a linear cost far from any bound the
    mean steps line up and sigma grows (a maximum-likelihood fit would shrink it)."""
    box = np.full((3, 2), 1e3)
    problem = _Quadratic(-box, box, np.ones((3, 2)), np.zeros((3, 2)), linear=True)
    s = EDAQChain.from_bounds(-box, box, 16)
    state, history = _run(s, problem, 0, 20, init_std=1e-4)
    assert float(state.sigma) > 10 * 1e-4
    assert np.all(np.diff(np.asarray(history["sigma"])) > 0)


@pytest.mark.parametrize("penalty", [100.0, 0.0])
def test_boundary_penalty_keeps_the_step_bounded(penalty):
    """Optimum at a corner of the box (a slope into the lower bounds): with the
    penalty the search settles at the corner and sigma shrinks; with clipping
    alone every sample beyond the corner costs the same and sigma runs away
    (the failure measured for CMA-ES at large populations, issue 28)."""
    lower, upper = np.zeros((3, 2)), np.ones((3, 2))
    problem = _Quadratic(lower, upper, np.ones((3, 2)), np.zeros((3, 2)), linear=True)
    s = EDAQChain.from_bounds(lower, upper, 64)
    state, history = _run(s, problem, 1, 100, boundary_weight=penalty)
    sigma = np.asarray(history["sigma"])
    # Measured (seed 1): 0.18 at generation 30 and 0.038 at 100 with the
    # penalty; 1.8 to 2.4 from generation 30 on without it.
    if penalty > 0:
        assert sigma[-1] < 0.05 < sigma[29]
        assert float(state.best_cost) < 1e-3
    else:
        assert np.all(sigma[29:] > 1.0)


def test_covariance_learns_an_ill_conditioned_quadratic():
    """Condition number 1e4, rotated by nothing but scaled per variable: the chain's
    covariance adapts; the diagonal Gaussian EDA with the same budget stalls."""
    lower, upper = np.zeros((3, 2)), np.ones((3, 2))
    scales = np.logspace(0, 4, 6).reshape(3, 2)
    problem = _Quadratic(lower, upper, scales, np.full((3, 2), 0.3))
    chain, _ = _run(EDAQChain.from_bounds(lower, upper, 16), problem, 2, 250)
    gauss, _ = _run(GaussianEDA(lower, upper, 16, 8), problem, 2, 250)
    assert float(chain.best_cost) < 1e-8
    assert float(chain.best_cost) < 1e-3 * float(gauss.best_cost)


def test_chain_model_beats_the_discrete_one_on_a_chain_problem():
    """chain-shift (each pose a shifted copy of the one before): at the paper's
    16 x 100, every one of 6 seeds of the continuous model ends below the
    discrete model's median (measured medians 0.020 and 0.057)."""
    problem = SyntheticProblem("chain-shift")
    keys = jax.random.split(jax.random.key(7), 6)

    def best(strategy):
        params = strategy.default_params()

        def one(key):
            carry = init_run(strategy, problem, key, params)
            return run_generations(strategy, problem, carry, params, 100)[0].state.best_cost

        return np.asarray(jax.jit(jax.vmap(one))(keys))

    chain = best(EDAQChain.from_problem(problem, 16))
    discrete = best(EDAQ.from_problem(problem, 16, 4))
    assert np.all(chain < np.median(discrete)), (chain, discrete)


def test_constructor_checks_num_elites():
    with pytest.raises(ValueError, match=r"EDAQChain\.num_elites = 16"):
        EDAQChain(np.zeros((3, 6)), np.ones((3, 6)), 16, 16)
    with pytest.raises(ValueError, match=r"EDAQChain\.num_elites = 'a'"):
        EDAQChain(np.zeros((3, 6)), np.ones((3, 6)), 16, "a")
    assert EDAQChain(np.zeros((3, 6)), np.ones((3, 6)), 16).elites == 8


def test_feasibility_first_orders_the_elite_by_feasibility_before_q():
    """Under feasibility-first the feasible elites weigh more than the infeasible
    ones, whatever the rewards say. Here the 4 samples of 16 with the largest
    first coordinate are feasible; below them the violation and the cost both
    fall with that coordinate, so the elite (8) is the 4 feasible samples and
    the 4 with the smallest first coordinate, and the rewards (which read the
    cost) favour the infeasible four. Only feasibility-first inside the elite
    moves the mean up; ordered by Q alone it moved down (measured)."""
    lower, upper = np.zeros((3, 2)), np.ones((3, 2))
    s = EDAQChain.from_bounds(lower, upper, 16, constraint_handling="feasibility_first")
    params = s.default_params()
    state = s.init(jax.random.key(3), params)
    population, state = s.ask(jax.random.key(4), state, params)
    first = population[:, 0, 0]
    threshold = jnp.sort(first)[-4]
    violation = jnp.where(first < threshold, 1.0 + first, 0.0)
    aux = {"violation": violation}
    new, _ = s.tell(jax.random.key(5), population, first, state, params, aux=aux)
    assert float(new.mean[0, 0]) > float(state.mean[0, 0])
