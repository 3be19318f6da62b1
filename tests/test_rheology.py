"""foam_md.rheology on signals whose answers are known (NumPy only, fast)."""
import numpy as np
import pytest

from foam_md import rheology
from foam_md.errors import FoamInputError


def _ar1(n, phi, sigma, seed):
  rng = np.random.default_rng(seed)
  x = np.zeros(n)
  noise = rng.normal(0., sigma, n)
  for k in range(1, n):
    x[k] = phi * x[k - 1] + noise[k]
  return x


def test_block_error_of_correlated_samples():
  """AR(1) samples x_k = phi x_{k-1} + e_k: the standard error of the mean
  of n samples is sigma / (1 - phi) / sqrt(n) (long-time limit); the block
  estimate over 40 independent series averages to it within 10 %, while
  the naive sqrt(var / n) is (1 + phi) / (1 - phi) times too small in variance."""
  n, phi, sigma = 2 ** 14, 0.9, 1.
  exact = sigma / (1. - phi) / np.sqrt(n)
  errors = [rheology.block_error(_ar1(n, phi, sigma, seed)) for seed in range(40)]
  assert np.mean(errors) == pytest.approx(exact, rel=0.1)
  naive = np.std(_ar1(n, phi, sigma, 0)) / np.sqrt(n)
  assert naive < 0.3 * exact


def test_steady_state_skips_the_transient():
  """An exponential transient (decay time 50 samples) onto a plateau 2.0
  with AR(1) noise: the steady state starts after the transient and its
  mean is the plateau within its error bar (times 3)."""
  t = np.arange(4000.)
  y = 2. + 5. * np.exp(-t / 50.) + 0.05 * _ar1(t.size, 0.5, 1., 3)
  s = rheology.steady_state(t, y)
  assert 100. < s.start < 1000.
  assert abs(s.mean - 2.) < 3. * s.error and s.error < 0.01
  with pytest.raises(FoamInputError):
    rheology.steady_state(t[:5], y[:5])


def test_oscillatory_moduli_of_a_known_response():
  """sigma = s0 + gamma0 (G' sin wt + G'' cos wt) after a transient: G', G''
  exactly from the first harmonic, with a third harmonic on uniform samples
  (orthogonal over whole cycles) and on uneven samples without it."""
  w, g0, G1, G2 = 0.3, 0.01, 2.5, 0.7
  period = 2 * np.pi / w

  def stress(t, harmonic):
    return (0.1 + g0 * (G1 * np.sin(w * t) + G2 * np.cos(w * t))
            + harmonic * np.sin(3 * w * t) + 0.3 * np.exp(-3. * t))
  uniform = np.linspace(0., 4.5 * period, 4501)
  uneven = np.sort(np.random.default_rng(0).uniform(0., 4.5 * period, 3000))
  for t, harmonic in ((uniform, 0.002), (uneven, 0.)):
    m = rheology.oscillatory_moduli(t, stress(t, harmonic), w, g0, transient_cycles=1.)
    assert m.cycles == 3
    assert m.storage == pytest.approx(G1, rel=1e-8) and m.loss == pytest.approx(G2, rel=1e-8)


def test_herschel_bulkley_fit_recovers_the_law():
  rates = np.logspace(-4, -1, 10)
  law = rheology.HerschelBulkley(0.02, 0.3, 0.45, ())
  rng = np.random.default_rng(1)
  error = 0.005 * law(rates)
  stress = law(rates) + error * rng.normal(size=rates.size)
  fit = rheology.herschel_bulkley(rates, stress, error)
  for got, want, err in zip((fit.yield_stress, fit.consistency, fit.exponent),
                            (0.02, 0.3, 0.45), fit.errors):
    assert abs(got - want) < 4 * err
  with pytest.raises(FoamInputError):
    rheology.herschel_bulkley(rates[:2], stress[:2])
