"""The image-monitor baseline: stop the robot while the live frame looks unfamiliar to the policy (FAIL-Detect style).

This is what a user would pick instead of a pose-space safe set: a failure detector on the policy's own
visual embedding, calibrated without failure data.

- **Score**: the squared Mahalanobis distance D^2 of the live frame's policy embedding under the embed
  stage's statistics: the mean and Ledoit-Wolf shrunk precision of the ``train`` split's frames
  (``artifacts/embed/recog.npz``, :class:`pipeline.recog.Recog`). The same encoder (tap and weights)
  the statistics were fitted with embeds the frame.
- **Threshold**: split-conformal on the ``calib`` split's frames (never the train frames the statistics
  were fitted on): with n calibration scores, the k-th smallest, k = ceil((n + 1)(1 - a)) for the chosen
  false-alarm rate a. For a new frame whose score is exchangeable with them,
  P(score > threshold) <= a, and > a - 1 / (n + 1) for continuous scores (:func:`conformal_threshold`).
  With k > n no finite threshold has that guarantee and the monitor never alarms.
- **Action**: while the monitor alarms, the robot stops (zero twist; the gripper holds its state).

Caveats, stated where the numbers are reported: the guarantee is per frame and marginal over the
calibration draw; frames of one episode are correlated, so the calibration frames are not i.i.d. and an
episode of T frames alarms at least once far more often than a. In the kinematic worlds the frame is a
function of the pose, so a stop that is not followed by a push lasts to the end of the episode.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, get_args

import numpy as np

from safeset.errors import ConfigError

CalibFrames = Literal["world", "demos"]
CALIB_FRAMES: tuple[str, ...] = get_args(CalibFrames)


@dataclass
class MonitorConfig:
    """The monitor baseline's calibration (see :mod:`pipeline.monitor`)."""

    false_alarm_rate: float = 0.05
    """Per-frame false-alarm rate a of the split-conformal threshold on the calib split's frames."""
    calib_frames: CalibFrames = "world"
    """Which frames of the calib split calibrate it: "world" (the calib episodes' poses seen by the evaluation
    world's camera, the camera the monitor watches at run time; tabletop backend only) or "demos" (the
    frames the demos recorded; the embedded default renders those with anti-aliasing, the world without)."""

    def __post_init__(self) -> None:
        if not 0.0 < self.false_alarm_rate < 1.0:
            raise ConfigError(f"monitor.false_alarm_rate must be in (0, 1), got {self.false_alarm_rate}")
        if self.calib_frames not in CALIB_FRAMES:
            raise ConfigError(f"monitor.calib_frames must be one of {list(CALIB_FRAMES)}, got {self.calib_frames!r}")


def conformal_threshold(scores: np.ndarray, false_alarm_rate: float) -> float:
    """The split-conformal threshold of calibration scores [n] at ``false_alarm_rate`` a.

    Returns the k-th smallest score, k = ceil((n + 1)(1 - a)), so that a new exchangeable score exceeds it
    with probability at most a; inf when k > n (too few scores for that rate: never alarm).
    """
    scores = np.sort(np.asarray(scores, np.float64).ravel())
    if scores.size == 0 or not np.all(np.isfinite(scores)):
        raise ValueError(f"conformal_threshold needs finite calibration scores, got {scores.size} values")
    if not 0.0 < false_alarm_rate < 1.0:
        raise ValueError(f"false_alarm_rate must be in (0, 1), got {false_alarm_rate}")
    # The small slack keeps an exact product such as 20 * 0.95 = 19 from rounding up to 20.
    k = math.ceil((scores.size + 1) * (1.0 - false_alarm_rate) - 1e-9)
    return float(scores[k - 1]) if k <= scores.size else math.inf


@dataclass
class Monitor:
    """Mahalanobis D^2 of frame embeddings against a conformal threshold; alarm = D^2 > threshold."""

    mean: np.ndarray  # [D] the train frames' embedding mean
    precision: np.ndarray  # [D, D] their Ledoit-Wolf shrunk precision
    threshold: float  # conformal threshold on D^2 (inf: never alarms)
    false_alarm_rate: float  # the rate the threshold was set for
    n_calib: int  # calibration frames
    calib_scores: np.ndarray | None = None  # [n_calib] D^2 of the calibration frames
    embed: Callable[[np.ndarray], np.ndarray] | None = None  # images [B, H, W, 3] uint8 -> embeddings [B, D]

    def score(self, emb: np.ndarray) -> np.ndarray:
        """D^2 [B] (float64) of embeddings [B, D]."""
        from pipeline.recog import mahalanobis_sq

        return mahalanobis_sq(np.asarray(emb, np.float64).reshape(len(emb), -1), self.mean, self.precision)

    def alarm(self, d2: np.ndarray) -> np.ndarray:
        """Alarm flags [B] for scores d2 [B]."""
        return np.asarray(d2, np.float64) > self.threshold

    @classmethod
    def calibrate(cls, mean: np.ndarray, precision: np.ndarray, calib_emb: np.ndarray, false_alarm_rate: float,
                  embed: Callable[[np.ndarray], np.ndarray] | None = None) -> Monitor:
        """A monitor whose threshold is set on calibration embeddings [n, D] at ``false_alarm_rate``."""
        m = cls(np.asarray(mean, np.float64), np.asarray(precision, np.float64), math.inf, false_alarm_rate,
                int(len(calib_emb)), embed=embed)
        m.calib_scores = m.score(calib_emb)
        m.threshold = conformal_threshold(m.calib_scores, false_alarm_rate)
        return m

    def info(self) -> dict[str, Any]:
        """JSON-able description for metrics files."""
        s = self.calib_scores
        return {"score": "mahalanobis_d2", "false_alarm_rate": self.false_alarm_rate, "n_calib": self.n_calib,
                "threshold": self.threshold if math.isfinite(self.threshold) else None,
                "calib_d2_median": float(np.median(s)) if s is not None and s.size else None}
