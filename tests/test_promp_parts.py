"""The ProMP's parts against their plain matrix forms: basis, shrinkage, conditioning, marginals, samples."""

import pytest
import torch

from torchrl_residual.promp import ProMP
from torchrl_residual.promp.basis import normalized_gaussian_basis
from torchrl_residual.promp.checks import as_phase, check_num_basis
from torchrl_residual.promp.conditioning import condition_gaussian
from torchrl_residual.promp.fitting import fit_gaussian

F64 = torch.float64


def _random_gaussian(num_basis: int, dim: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    dn = dim * num_basis
    a = 0.05 * torch.randn(dn, dn, generator=g, dtype=F64)
    return 0.1 * torch.randn(dn, generator=g, dtype=F64), a @ a.T + 1e-4 * torch.eye(dn, dtype=F64)


def _big_phi(z0: float, num_basis: int, dim: int) -> torch.Tensor:
    """``Φ_{z0} = I_D ⊗ φ_{z0}``, ``[D N, D]``, dimension-major like the weights."""
    phi = normalized_gaussian_basis(torch.tensor(z0, dtype=F64), num_basis)  # [N]
    return torch.kron(torch.eye(dim, dtype=F64), phi[:, None])


def test_basis_helpers_validate_and_do_not_mutate():
    z = torch.tensor([0.0, 0.5, 1.0], dtype=F64)
    before = z.clone()
    normalized_gaussian_basis(z, 5)
    assert torch.equal(z, before)
    assert as_phase(torch.tensor([0, 1])).dtype == F64  # integer phases become float
    assert as_phase(torch.tensor([0.5], dtype=torch.float32)).dtype == torch.float32
    for bad in (1, 2.0, True, "3"):
        with pytest.raises(ValueError, match="num_basis"):
            check_num_basis(bad)
    with pytest.raises(ValueError, match="z0: phase must lie in"):
        as_phase(1.5, "z0")


def test_shrinkage_keeps_variances_and_scales_correlations():
    g = torch.Generator().manual_seed(0)
    trajs = [torch.randn(40, 2, generator=g, dtype=F64).cumsum(0) for _ in range(5)]
    sample_mean, sample_cov, _ = fit_gaussian(trajs, 6, 1e-6, 0.0, "diagonal")  # κ = 0: S itself
    mean, cov, _ = fit_gaussian(trajs, 6, 1e-6, 0.5, "diagonal")
    rho = 0.5 / (5 + 0.5)
    assert torch.equal(mean, sample_mean)
    assert torch.allclose(cov.diagonal(), sample_cov.diagonal(), rtol=1e-12)
    off = ~torch.eye(12, dtype=torch.bool)
    assert torch.allclose(cov[off], (1 - rho) * sample_cov[off], rtol=1e-12)
    assert torch.linalg.eigvalsh(cov).min() > 0  # positive definite although rank(S) = 4


@pytest.mark.parametrize("z0", [0.0, 0.4, 1.0])
def test_conditioning_equals_the_dense_kalman_update(z0):
    n, d = 7, 3
    mean, cov = _random_gaussian(n, d, seed=1)
    g = torch.Generator().manual_seed(2)
    y = 0.1 * torch.randn(5, d, generator=g, dtype=F64)  # [B, D]
    a = torch.randn(5, d, d, generator=g, dtype=F64)
    cov_y = 1e-3 * (a @ a.mT + 0.1 * torch.eye(d, dtype=F64))  # [B, D, D]
    phi0 = normalized_gaussian_basis(torch.tensor(z0, dtype=F64), n)
    new_mean, new_cov = condition_gaussian(mean, cov, phi0, y, cov_y)
    big = _big_phi(z0, n, d)  # [DN, D]
    for i in range(5):
        gain = cov @ big @ torch.linalg.inv(cov_y[i] + big.T @ cov @ big)  # [DN, D]  K
        assert torch.allclose(new_mean[i], mean + gain @ (y[i] - big.T @ mean), atol=1e-12)
        assert torch.allclose(new_cov[i], cov - gain @ big.T @ cov, atol=1e-12)


def test_marginal_variance_is_the_covariance_diagonal_for_batches():
    mean, cov = _random_gaussian(6, 3, seed=3)
    promp = ProMP(mean, cov, 6)
    g = torch.Generator().manual_seed(4)
    a = torch.randn(4, 3, 3, generator=g, dtype=F64)
    batch = promp.condition(0.3, 0.1 * torch.randn(4, 3, generator=g, dtype=F64), 1e-3 * (a @ a.mT + 0.1))
    for z in (torch.linspace(0, 1, 30, dtype=F64), torch.rand(4, 1, generator=g, dtype=F64)):
        diag = batch.cov(z).diagonal(dim1=-2, dim2=-1)  # [B, T, D]
        assert torch.allclose(batch.var(z), diag.clamp_min(0.0), rtol=1e-12, atol=1e-18)


def test_conditioned_samples_match_the_analytic_moments():
    promp = ProMP(*_random_gaussian(8, 2, seed=5), 8)
    y, cov_y = torch.tensor([0.2, -0.1], dtype=F64), torch.tensor([[4e-4, 1e-4], [1e-4, 2e-4]], dtype=F64)
    cond = promp.condition(0.5, y, cov_y)
    z = torch.linspace(0, 1, 21, dtype=F64)
    samples = cond.sample_trajectories(z, 20000, generator=torch.Generator().manual_seed(6))  # [S, T, D]
    std = cond.std(z)  # [T, D]
    assert ((samples.std(0) - std).abs() / std).max() < 0.03
    assert ((samples.mean(0) - cond.mean(z)).abs() / std).max() < 0.05
    # at the via-point: the posterior is the product of the prior marginal and the observation
    prior, m = promp.cov(0.5)[0], promp.mean(0.5)[0]
    post = torch.linalg.inv(torch.linalg.inv(prior) + torch.linalg.inv(cov_y))
    assert torch.allclose(cond.cov(0.5)[0], post, rtol=1e-8)
    assert torch.allclose(
        cond.mean(0.5)[0], post @ (torch.linalg.solve(prior, m) + torch.linalg.solve(cov_y, y))
    )
    via = samples[:, 10]  # [S, D], z = 0.5
    assert ((via.std(0) - post.diagonal().sqrt()).abs() / post.diagonal().sqrt()).max() < 0.03
