"""Tiny analytic safe-set artifacts, written with the same schema code the grid stage uses.

Two analytic functions of xi = (p, phi):
    - "quadratic": h = r0^2 - |p - c|^2 - w_phi |phi - phi_c|^2 (smooth; multilinear interpolation of its
      gradient is exact, since the gradient is linear in xi).
    - "cone": h = r0 - |p - c| - w_phi |phi| (the issue's example; kinked at its apex).
    - "linear": h = r0 + slope . (xi - (c, phi_c)) (interpolation reproduces h and its gradient exactly).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from safeset.conventions import matrix_to_quat, so3_exp
from safeset.schema import write_safeset


@dataclass
class Analytic:
    """An analytic h(xi) with its gradient, and the grid it is sampled on."""

    kind: str = "quadratic"
    center: tuple[float, float, float] = (0.5, 0.0, 0.3)
    phi_center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    r0: float = 0.1
    w_phi: float = 0.02
    lower: tuple[float, ...] = (0.35, -0.15, 0.15, -0.6, -0.6, -0.6)
    step: tuple[float, ...] = (0.03, 0.03, 0.03, 0.15, 0.15, 0.15)
    shape: tuple[int, ...] = (11, 11, 11, 9, 9, 9)
    reference_rotvec: tuple[float, float, float] = (0.3, -0.2, 2.5)
    h_out: float = -1.0
    alpha: float = 2.0
    support_radius: float | None = None  # nodes with |p - c| above it have no support
    slope: tuple[float, ...] = (0.5, -0.3, 0.2, 0.05, -0.08, 0.03)  # "linear" only
    extra: dict = field(default_factory=dict)

    def _offset(self, xi: np.ndarray) -> np.ndarray:
        return xi - np.concatenate([np.asarray(self.center), np.asarray(self.phi_center)])

    @property
    def reference_quat_xyzw(self) -> np.ndarray:
        return matrix_to_quat(so3_exp(np.asarray(self.reference_rotvec)))

    def h(self, xi: np.ndarray) -> np.ndarray:
        """h [...] at xi [..., 6]."""
        p, phi = xi[..., :3] - np.asarray(self.center), xi[..., 3:]
        if self.kind == "linear":
            return self.r0 + self._offset(xi) @ np.asarray(self.slope)
        if self.kind == "quadratic":
            dphi = phi - np.asarray(self.phi_center)
            return self.r0**2 - np.sum(p * p, axis=-1) - self.w_phi * np.sum(dphi * dphi, axis=-1)
        return self.r0 - np.linalg.norm(p, axis=-1) - self.w_phi * np.linalg.norm(phi, axis=-1)

    def grad(self, xi: np.ndarray) -> np.ndarray:
        """dh/dxi [..., 6] at xi [..., 6]."""
        p, phi = xi[..., :3] - np.asarray(self.center), xi[..., 3:]
        if self.kind == "linear":
            return np.broadcast_to(np.asarray(self.slope, dtype=np.float64), xi.shape).copy()
        if self.kind == "quadratic":
            return np.concatenate([-2 * p, -2 * self.w_phi * (phi - np.asarray(self.phi_center))], axis=-1)
        np_ = np.maximum(np.linalg.norm(p, axis=-1, keepdims=True), 1e-12)
        nf = np.maximum(np.linalg.norm(phi, axis=-1, keepdims=True), 1e-12)
        return np.concatenate([-p / np_, -self.w_phi * phi / nf], axis=-1)

    def nodes(self) -> np.ndarray:
        """Grid node coordinates [n0..n5, 6]."""
        axes = [lo + s * np.arange(n) for lo, s, n in zip(self.lower, self.step, self.shape, strict=True)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)

    def support(self, xi: np.ndarray) -> np.ndarray:
        if self.support_radius is None:
            return np.ones(xi.shape[:-1], dtype=bool)
        return np.linalg.norm(xi[..., :3] - np.asarray(self.center), axis=-1) <= self.support_radius


def write_analytic(path: Path, spec: Analytic | None = None, **write_kwargs) -> Path:
    """Sample ``spec`` on its grid and write it with :func:`safeset.schema.write_safeset`."""
    spec = spec or Analytic()
    xi = spec.nodes()
    h = spec.h(xi)
    support = spec.support(xi)
    h = np.maximum(h, spec.h_out)  # the schema wants h_out to be the smallest value
    kwargs = dict(
        h=h, grad_h=spec.grad(xi), support=support, lower=spec.lower, step=spec.step,
        reference_quat_xyzw=spec.reference_quat_xyzw, tau=0.25, kappa=1.0, h_out=spec.h_out, alpha=spec.alpha,
        fov=np.where(support, 0.9, 0.0), recog=np.where(support, 0.8, 0.0), m_low=np.where(support, 0.5, 0.0),
        encoder_id="test-encoder", encoder_hash="sha256:0", input_hashes={"score": "sha256:1"},
        params={"kind": spec.kind, "r0": spec.r0}, provenance={"writer": "tests/safeset_factory.py"},
    )
    kwargs.update(write_kwargs)
    return write_safeset(path, **kwargs)
