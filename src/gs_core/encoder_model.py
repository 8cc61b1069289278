"""The motor encoder's scale and offset, estimated online from the tracked turn.

A real encoder (or a commanded rate standing in for one) reports the turn off by a scale
factor: a gear ratio or a wheel radius slightly off, 0.5 % in the n2 variant. Over a turn
that is 1.8 degrees, far above what tracking resolves, so a prior on the bare encoder angle
would pull every frame towards a drifting pose. Tracking measures the true turn since the
first frame (whose pose is known) each frame; the least-squares fit of

    tracked_turn = s * encoder_turn + b

is a pair of running sums. The offset b is the first frame's own angle error: the known first
pose fixes the base through that frame's encoder reading, so a wobble of it shifts every later
turn by the same angle, and a fit through the origin would turn that shift into a scale error
(measured on room3n1, 30 frames: s off by 0.0017 without b). `scale_weight` pulls s towards 1
as that many rad^2 of turn seen at scale 1 would, and OFFSET_WEIGHT pulls b towards 0 as one
frame would, so the first frames (little turn, much wobble) cannot throw either far.
"""
from __future__ import annotations

from collections import deque

import numpy as np

OFFSET_WEIGHT = 1.0


class EncoderScale:
    def __init__(self, scale_weight: float = 0.01):
        self._scale_weight = scale_weight
        self._sums = np.zeros(5)            # n, sum x, sum y, sum x^2, sum x y
        self.scale, self.offset = 1.0, 0.0

    @property
    def observations(self) -> int:
        return int(self._sums[0])

    def observe(self, encoder_turn: float, tracked_turn: float) -> None:
        x, y = encoder_turn, tracked_turn
        self._sums += (1.0, x, y, x * x, x * y)
        n, sx, sy, sxx, sxy = self._sums
        w = self._scale_weight
        A = np.array([[sxx + w, sx], [sx, n + OFFSET_WEIGHT]])
        self.scale, self.offset = np.linalg.solve(A, np.array([sxy + w, sy]))


class EncoderAgreement:
    """The encoder prior's sigmas, from how far tracked poses have been from it lately.

    A fixed sigma is either too loose for a good encoder (the clean simulator's is exact, and
    tracking drifting by a tenth of a millimetre a frame goes unchecked) or too tight for a
    wobbling one (n1: 1-3 mm, 0.1-0.3 deg; the prior would hold the wobble in). The RMS of the
    last `window` prior residuals (tracked pose against the prior, translation and rotation
    apart) is the sigma, between the floor and the configured sigma. Tracking resolves far
    less than the wobble, so on a wobbling rig the RMS stays at the wobble; on an exact encoder
    the residuals shrink as the prior tightens, until the floor.
    """

    def __init__(self, config):
        self.config = config
        self._residuals: deque[np.ndarray] = deque(maxlen=max(1, config.encoder_sigma_window))

    def observe(self, residual: np.ndarray) -> None:
        self._residuals.append(np.asarray(residual, dtype=np.float64))

    def sigmas(self) -> tuple[float, float]:
        c = self.config
        if not c.encoder_sigma_adaptive or len(self._residuals) < self._residuals.maxlen // 2:
            return c.prior_sigma_translation, c.prior_sigma_rotation
        r = np.stack(self._residuals)
        translation = float(np.sqrt(np.mean(r[:, :3] ** 2)))
        rotation = float(np.sqrt(np.mean(r[:, 3:] ** 2)))
        return (float(np.clip(translation, c.encoder_sigma_floor_translation, c.prior_sigma_translation)),
                float(np.clip(rotation, c.encoder_sigma_floor_rotation, c.prior_sigma_rotation)))
