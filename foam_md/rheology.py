"""Rheology of a flow's records: steady states, moduli, flow curves.

- :func:`steady_state`: where a record settles (the truncation that
  minimises the marginal standard error, MSER, White 1997), its mean and
  the error bar of that mean by block averaging (Flyvbjerg & Petersen,
  J. Chem. Phys. 91, 461, 1989: the standard error of block means, blocks
  doubled until it stops growing; the largest estimate over levels with at
  least :data:`MIN_BLOCKS` blocks: on AR(1) series it is within 6 % of the
  exact error on average, 12-15 % scatter; 8 blocks overestimate by 10-20 %,
  32 underestimate short series).
- :func:`oscillatory_moduli`: ``G'`` and ``G''`` from the first harmonic of
  the stress over whole cycles after a transient, by least squares on
  ``sigma0 + gamma0 (G' sin wt + G'' cos wt)`` (the Fourier projection
  ``G' = (2 / gamma0) <sigma sin wt>`` when the samples are uniform).
- :func:`simple_shear_modulus`: the modulus a slow, small simple shear
  sees, ``C_abab`` of the elastic moduli plus the pre-stress term.
- :func:`herschel_bulkley`: ``sigma = sigma_y + K gammadot^n`` fitted to a
  flow curve (SciPy's ``curve_fit``, weighted by the error bars).

Units: stresses and moduli gamma / R0, rates 1 / tau.
"""
from dataclasses import asdict, dataclass
from typing import Optional

import numpy as np
from scipy.optimize import curve_fit

from foam_md.errors import FoamInputError

MIN_BLOCKS = 16
# MSER looks for the start of the steady state in the first half of a record
MSER_FRACTION = 0.5
# and judges it on means of this many samples (MSER-5)
MSER_BATCH = 5


@dataclass(frozen=True)
class SteadyState:
  """A record's steady state: ``mean`` and its standard ``error``, from
  ``start`` (time) on, over ``samples`` records."""
  mean: float
  error: float
  start: float
  samples: int

  def to_json(self) -> dict:
    return asdict(self)


def block_error(x) -> float:
  """Standard error of the mean of correlated samples ``x`` ``[m]`` by
  block averaging (module docstring); NaN for fewer than 2 samples."""
  x = np.asarray(x, float)
  if x.size < 2:
    return float('nan')
  best = 0.
  while x.size >= 2:
    if x.size >= MIN_BLOCKS or best == 0.:
      best = max(best, float(np.std(x, ddof=1) / np.sqrt(x.size)))
    if x.size < 2 * MIN_BLOCKS:
      break
    m = x.size // 2
    x = 0.5 * (x[:2 * m:2] + x[1:2 * m:2])
  return best


def steady_state(time, value) -> SteadyState:
  """The steady state of ``value`` ``[m]`` recorded at ``time`` ``[m]``:
  the MSER-5 truncation within the first half, then the mean and its
  block-averaged error bar."""
  time, value = np.asarray(time, float), np.asarray(value, float)
  if value.size < 2 * MSER_BATCH:
    raise FoamInputError(f'steady state: {value.size} records are too few (need '
                         f'{2 * MSER_BATCH}); record more often or run longer')
  batches = value[:value.size // MSER_BATCH * MSER_BATCH].reshape(-1, MSER_BATCH).mean(1)
  k = batches.size
  cuts = np.arange(int(k * MSER_FRACTION) + 1)
  mser = [np.var(batches[d:]) / (k - d) for d in cuts]
  start = int(cuts[int(np.argmin(mser))]) * MSER_BATCH
  kept = value[start:]
  return SteadyState(float(np.mean(kept)), block_error(kept), float(time[start]), int(kept.size))


@dataclass(frozen=True)
class Moduli:
  """Storage and loss moduli ``G'``, ``G''`` (gamma / R0) of an oscillation
  at angular ``frequency``, from ``cycles`` whole cycles after ``start``
  (time); ``residual``: rms of the stress beyond the first harmonic."""
  storage: float
  loss: float
  frequency: float
  cycles: int
  start: float
  residual: float

  def to_json(self) -> dict:
    return asdict(self)


def oscillatory_moduli(time, stress, frequency: float, amplitude: float,
                       transient_cycles: float = 1.) -> Moduli:
  """``G'``, ``G''`` of a shear ``amplitude sin(frequency t)`` from the
  shear ``stress`` ``[m]`` at ``time`` ``[m]``: the first harmonic over the
  whole cycles after ``transient_cycles``."""
  time, stress = np.asarray(time, float), np.asarray(stress, float)
  period = 2. * np.pi / frequency
  start = transient_cycles * period
  cycles = int(np.floor((time[-1] - start) / period * (1. + 1e-9)))
  if cycles < 1:
    raise FoamInputError(f'oscillatory moduli: the run holds {time[-1] / period:.3g} cycles; '
                         f'it needs at least one after the transient of {transient_cycles:g}')
  window = (time >= start - 1e-9 * period) & (time <= start + cycles * period * (1. + 1e-9))
  t, s = time[window], stress[window]
  basis = np.stack([np.ones_like(t), amplitude * np.sin(frequency * t),
                    amplitude * np.cos(frequency * t)], axis=1)
  coef, *_ = np.linalg.lstsq(basis, s, rcond=None)
  residual = float(np.sqrt(np.mean((s - basis @ coef) ** 2)))
  return Moduli(float(coef[1]), float(coef[2]), float(frequency), cycles, float(start), residual)


def simple_shear_modulus(voigt, stress, plane: str = 'xy') -> float:
  """``(1/V) d^2 U / d gamma^2`` of the simple shear ``F = I + gamma e_a
  e_b^T`` of plane ``"ab"`` at a relaxed state with elastic moduli ``voigt``
  ``[6, 6]`` (:func:`foam_md.mechanics.moduli`, whose strains are the
  symmetric ``I + e``) and stress ``[3, 3]`` (``(1/V) dU/de``: tension
  positive): ``C_abab + (3 sigma_bb - sigma_aa) / 4``. The two strains
  differ at second order (``F^T F`` has ``gamma^2 e_b e_b^T``, the
  symmetric strain ``gamma^2 (e_a e_a^T + e_b e_b^T) / 4``), which the
  pre-stress weighs; it is what G' tends to as the frequency goes to 0."""
  axes = 'xyz'
  a, b = axes.index(plane[0]), axes.index(plane[1])
  index = {(1, 2): 3, (0, 2): 4, (0, 1): 5}[tuple(sorted((a, b)))]
  stress = np.asarray(stress, float)
  return float(np.asarray(voigt)[index, index] + (3. * stress[b, b] - stress[a, a]) / 4.)


@dataclass(frozen=True)
class HerschelBulkley:
  """``sigma = yield_stress + consistency * rate^exponent`` and the
  standard errors of the three (from the fit's covariance)."""
  yield_stress: float
  consistency: float
  exponent: float
  errors: tuple

  def __call__(self, rate):
    return self.yield_stress + self.consistency * np.asarray(rate, float) ** self.exponent

  def to_json(self) -> dict:
    return {'yield_stress': self.yield_stress, 'consistency': self.consistency,
            'exponent': self.exponent, 'errors': list(self.errors)}


def herschel_bulkley(rate, stress, error: Optional[np.ndarray] = None) -> HerschelBulkley:
  """Fit ``sigma_y + K rate^n`` to a flow curve (``[m]`` rates > 0, stresses
  and optional error bars) with SciPy's ``curve_fit`` (sigma_y >= 0, K > 0,
  0 < n <= 2)."""
  rate, stress = np.asarray(rate, float), np.asarray(stress, float)
  if rate.size < 3 or np.any(~(rate > 0)):
    raise FoamInputError('herschel_bulkley: needs at least 3 rates, all > 0')

  def law(r, sy, K, n):
    return sy + K * r ** n
  sigma = None if error is None else np.maximum(np.asarray(error, float), 1e-300)
  p0 = (max(float(stress.min()), 0.) * 0.9, max(float(np.ptp(stress)), 1e-12), 0.5)
  p, cov = curve_fit(law, rate, stress, p0=p0, sigma=sigma, absolute_sigma=error is not None,
                     bounds=([0., 0., 1e-3], [np.inf, np.inf, 2.]), maxfev=20000)
  return HerschelBulkley(float(p[0]), float(p[1]), float(p[2]),
                         tuple(float(e) for e in np.sqrt(np.diag(cov))))
