"""Noisy, biased measurements of the vehicle's state at the sensor rate (``docs/world.md``).

Channels, in the physics' state order: altitude ``r_up`` (m), ``r_north`` (m), ``v_up`` and
``v_north`` (m/s), pitch ``phi`` (rad) and pitch rate ``omega`` (rad/s), each with 1-sigma white
Gaussian noise; the pitch-rate channel also carries a constant gyro bias. The leg-height (radar
altimeter) reading gets the altitude channel's sigma, drawn independently.

The noise of sample ``k`` (the one at ``t = k / rate_hz``) is a deterministic function of
``(seed, k)``: blocks of :data:`NOISE_BLOCK` samples come from their own seeded generator, so
the value does not depend on which samples were asked for before, and two engines that sample the
same instants see the same noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from starship_mj.layout import BASE_LAYOUT, BASE_SLICE, OMEGA
from starship_mj.scenario import Sensors

# Measured channels: the rigid-body states, in the layout's order; the leg height comes after them.
CHANNELS = BASE_LAYOUT.names
N_CHANNELS = BASE_LAYOUT.size
PITCH_RATE = OMEGA
NOISE_BLOCK = 1024  # samples per seeded block of noise
# Distinguishes the sensor noise stream from other seeded streams drawn from the same run seed.
_STREAM = 0x5E_45


@dataclass(frozen=True)
class SensorModel:
    """Noise and bias of the measurement channels, SI units and radians.

    Parameters
    ----------
    rate_hz : float
        Sample rate (Hz).
    sigma : tuple of float
        1-sigma noise of each channel of :data:`CHANNELS` (m, m, m/s, m/s, rad, rad/s).
    gyro_bias_rad_s : float
        Constant bias added to the pitch-rate channel (rad/s).
    leg_height_sigma_m : float
        1-sigma noise of the leg-height (radar) reading (m).
    """

    rate_hz: float
    sigma: tuple[float, ...]
    gyro_bias_rad_s: float = 0.0
    leg_height_sigma_m: float = 0.0

    @classmethod
    def from_section(cls, sensors: Sensors) -> SensorModel:
        """From ``[sensors]``: one velocity sigma for both components, degrees become radians."""
        return cls(
            rate_hz=sensors.rate_hz,
            sigma=(
                sensors.altitude_m,
                sensors.north_m,
                sensors.velocity_m_s,
                sensors.velocity_m_s,
                math.radians(sensors.pitch_deg),
                math.radians(sensors.pitch_rate_deg_s),
            ),
            gyro_bias_rad_s=math.radians(sensors.gyro_bias_deg_s),
            leg_height_sigma_m=sensors.altitude_m,
        )

    @property
    def period_s(self) -> float:
        """Time between samples (s)."""
        return 1.0 / self.rate_hz

    @property
    def perfect(self) -> bool:
        """True when every reading is the true value (no noise, no bias)."""
        return not any(self.sigma) and self.gyro_bias_rad_s == 0.0 and not self.leg_height_sigma_m

    def covariance(self) -> np.ndarray:
        """Measurement noise covariance ``diag(sigma^2)`` of :data:`CHANNELS`, shape (6, 6)."""
        return np.diag(np.square(self.sigma))


@dataclass(frozen=True)
class Measurement:
    """One sample: its index and time, the channel readings and the leg-height reading."""

    index: int
    time_s: float
    z: np.ndarray  # shape (6,), the channels of CHANNELS
    leg_height_m: float


class SensorSuite:
    """Draws the measurements of one flight; deterministic per ``seed``.

    Parameters
    ----------
    model : SensorModel
    seed : int
        The flight's sensor-noise seed (Monte Carlo draws one per run).
    """

    def __init__(self, model: SensorModel, seed: int) -> None:
        self.model = model
        self.seed = int(seed)
        self._sigma = np.array([*model.sigma, model.leg_height_sigma_m])
        self._bias = np.zeros(N_CHANNELS)
        self._bias[PITCH_RATE] = model.gyro_bias_rad_s
        self._blocks: dict[int, np.ndarray] = {}

    def sample_index(self, t_s: float) -> int:
        """Index of the sample at (or within rounding of) ``t_s``: ``round(t_s * rate_hz)``."""
        return round(t_s * self.model.rate_hz)

    def noise(self, k: int) -> np.ndarray:
        """Unit-variance noise of sample ``k``, shape (7,): the 6 channels, then the leg height."""
        block, row = divmod(k, NOISE_BLOCK)
        if block not in self._blocks:
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, _STREAM, block]))
            self._blocks[block] = rng.standard_normal((NOISE_BLOCK, N_CHANNELS + 1))
        return self._blocks[block][row]

    def noise_block(self, block: int) -> np.ndarray:
        """Unit-variance noise of samples ``block * NOISE_BLOCK`` onward, shape
        (:data:`NOISE_BLOCK`, 7) (read-only: the rows :meth:`noise` returns)."""
        self.noise(block * NOISE_BLOCK)
        rows = self._blocks[block]
        rows.flags.writeable = False
        return rows

    @property
    def scale(self) -> np.ndarray:
        """The noise scale of each reading (7,): the channels' sigmas, then the leg height's."""
        return self._sigma

    @property
    def bias(self) -> np.ndarray:
        """The constant bias of each channel (6,): the gyro bias on the pitch rate."""
        return self._bias

    def measure(self, k: int, state: np.ndarray, leg_height_m: float = math.nan) -> Measurement:
        """Sample ``k`` of the true ``state`` (shape (6,), :data:`CHANNELS`) and leg height (m)."""
        e = self.noise(k)
        x = np.asarray(state, dtype=float)[BASE_SLICE]
        z = reading(x, self._bias, self._sigma[:N_CHANNELS], e[:N_CHANNELS])
        leg = float(leg_height_m) + float(self._sigma[-1] * e[-1])
        return Measurement(k, k * self.model.period_s, z, leg)


def reading(true_value: Any, bias: Any, sigma: Any, unit_noise: Any) -> Any:
    """A sensor's reading of ``true_value``: ``(x + bias) + sigma e`` (floats or arrays alike;
    traced into the native flight's C, ``sm_reading``)."""
    return (true_value + bias) + sigma * unit_noise
