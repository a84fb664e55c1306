"""Min-max normalisation (Sec. III-B: "Input values were normalized by using min-max normalization").

Maps each channel's training range [lo, hi] onto [-1, 1] (default) or [0, 1]. Fitted on the training episodes only, so
the validation score is not flattered by ranges it should not know. A channel with (near) zero range would divide by
zero; it is widened to a unit span centred on its value, so that constant maps to the middle of the target range.
The fit also keeps each channel's mean over the same samples: the value an ablation holds an input at (`typical`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from kinova_bcil.errors import LearningError

FloatArray = npt.NDArray[np.float64]
NormRange = Literal["-1..1", "0..1"]


@dataclass(frozen=True)
class MinMaxNormalizer:
    """x_n = a + (b - a) (x - lo) / (hi - lo), with [a, b] the target range; per channel."""

    lo: FloatArray
    hi: FloatArray
    range: NormRange = "-1..1"
    # each channel's mean over the samples fitted on; None in checkpoints written before it was kept
    mean: FloatArray | None = None

    @property
    def bounds(self) -> tuple[float, float]:
        return (-1.0, 1.0) if self.range == "-1..1" else (0.0, 1.0)

    @classmethod
    def fit(cls, x: npt.ArrayLike, range: NormRange = "-1..1") -> MinMaxNormalizer:
        """Fit on samples (..., C): the range of every channel over all leading axes."""
        a = np.asarray(x, dtype=np.float64)
        if a.ndim < 1 or a.size == 0:
            raise LearningError("cannot fit a normaliser on no samples")
        a = a.reshape(-1, a.shape[-1])
        if not np.all(np.isfinite(a)):
            raise LearningError("cannot fit a normaliser: the data contain NaN or infinity")
        lo, hi = a.min(axis=0), a.max(axis=0)
        # Zero-range guard: relative to the magnitude so a large constant is still caught.
        tiny = (hi - lo) <= 1e-12 * np.maximum(1.0, np.abs(lo))
        centre = 0.5 * (lo + hi)
        lo = np.where(tiny, centre - 0.5, lo)
        hi = np.where(tiny, centre + 0.5, hi)
        return cls(lo=lo, hi=hi, range=range, mean=a.mean(axis=0))

    def typical(self) -> tuple[FloatArray, str]:
        """Each channel's typical training value and what it is: the training mean, or, for a normaliser that kept
        only the range (an older checkpoint), the middle of the range."""
        if self.mean is not None:
            return self.mean.copy(), "training mean"
        return 0.5 * (self.lo + self.hi), "midpoint of the training range"

    @property
    def _scale(self) -> FloatArray:
        a, b = self.bounds
        return (b - a) / (self.hi - self.lo)

    def transform(self, x: npt.ArrayLike) -> FloatArray:
        a, _ = self.bounds
        return (np.asarray(x, dtype=np.float64) - self.lo) * self._scale + a

    def inverse(self, xn: npt.ArrayLike) -> FloatArray:
        a, _ = self.bounds
        return (np.asarray(xn, dtype=np.float64) - a) / self._scale + self.lo

    def to_dict(self) -> dict[str, Any]:
        """Plain lists and strings only, so a checkpoint loads with torch.load(weights_only=True)."""
        out: dict[str, Any] = {"lo": self.lo.tolist(), "hi": self.hi.tolist(), "range": self.range}
        if self.mean is not None:
            out["mean"] = self.mean.tolist()
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MinMaxNormalizer:
        try:
            lo = np.asarray(d["lo"], dtype=np.float64)
            hi = np.asarray(d["hi"], dtype=np.float64)
            rng = d["range"]
            mean = None if d.get("mean") is None else np.asarray(d["mean"], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as e:
            raise LearningError(f"normaliser in checkpoint is malformed: {e}") from None
        if lo.shape != hi.shape or lo.ndim != 1 or not np.all(hi > lo) or rng not in ("-1..1", "0..1"):
            raise LearningError("normaliser in checkpoint is malformed: bad bounds or range")
        if mean is not None and (mean.shape != lo.shape or not np.all(np.isfinite(mean))):
            raise LearningError("normaliser in checkpoint is malformed: its mean does not fit its bounds")
        return cls(lo=lo, hi=hi, range=rng, mean=mean)
