"""The Gaussian splat container and its standard 3DGS PLY file.

Convention: the splat lives in the robot base frame (world W, metres). Quaternions are (w, x, y, z) as
in gsplat and the 3DGS PLY (``rot_0`` is w), not the (x, y, z, w) of ``safeset.conventions``; scales
are stored as logs, opacities as logits, colours as real spherical-harmonic coefficients whose DC term
maps to RGB by ``0.5 + SH_C0 * f_dc`` (the 3DGS and gsplat convention).

The PLY holds one ``vertex`` element with exactly the 3DGS properties, so it opens in common splat
viewers. Everything else this project needs (training camera centres and viewing axes for the
per-view confidence, the camera mount and intrinsics used in training, the frame name) is written as
``comment safeset ...`` header lines, which every PLY reader skips.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from pipeline.io import atomic_output, to_jsonable
from pipeline.splat.rasterize import SH_C0
from safeset.errors import MissingInputError, SafesetInputError

PLY_FRAME = "robot_base"
_META_PREFIX = "comment safeset "


class SplatFileError(SafesetInputError):
    """A splat file that is not a (supported) 3DGS PLY; the message names the file."""


@dataclass
class GaussianSplat:
    """Gaussian parameters (unactivated, as optimised) plus the training cameras.

    Attributes:
        means: [N, 3] centres in the world (robot base) frame.
        quats: [N, 4] rotations, (w, x, y, z), not necessarily unit.
        log_scales: [N, 3] log standard deviations along the Gaussian's axes.
        logit_opacities: [N] opacity logits.
        sh: [N, K, 3] SH coefficients, K = (sh_degree + 1)².
        camera_centers: [M, 3] centres of the training cameras (world frame).
        camera_axes: [M, 3] unit viewing directions (camera +z) of the training cameras.
        meta: JSON-able extras: ``eef_from_cam``, ``K``, ``width``, ``height``, ``background``, ...
    """

    means: Tensor
    quats: Tensor
    log_scales: Tensor
    logit_opacities: Tensor
    sh: Tensor
    camera_centers: Tensor = field(default_factory=lambda: torch.zeros(0, 3))
    camera_axes: Tensor = field(default_factory=lambda: torch.zeros(0, 3))
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = self.means.shape[0]
        shapes = {"means": (n, 3), "quats": (n, 4), "log_scales": (n, 3), "logit_opacities": (n,)}
        for name, shape in shapes.items():
            if tuple(getattr(self, name).shape) != shape:
                raise ValueError(f"GaussianSplat.{name} must have shape {list(shape)}, "
                                 f"got {list(getattr(self, name).shape)}")
        k = self.sh.shape[1] if self.sh.ndim == 3 else -1
        if self.sh.ndim != 3 or self.sh.shape[0] != n or self.sh.shape[2] != 3 or math.isqrt(k) ** 2 != k:
            raise ValueError(f"GaussianSplat.sh must have shape [N, (d+1)^2, 3], got {list(self.sh.shape)}")
        if self.camera_centers.shape != self.camera_axes.shape or self.camera_centers.shape[-1:] != (3,):
            raise ValueError("GaussianSplat.camera_centers and camera_axes must both be [M, 3], got "
                             f"{list(self.camera_centers.shape)} and {list(self.camera_axes.shape)}")

    @property
    def num_gaussians(self) -> int:
        return int(self.means.shape[0])

    @property
    def sh_degree(self) -> int:
        return math.isqrt(self.sh.shape[1]) - 1

    @property
    def scales(self) -> Tensor:
        return torch.exp(self.log_scales)

    @property
    def opacities(self) -> Tensor:
        return torch.sigmoid(self.logit_opacities)

    def to(self, device: torch.device | str, dtype: torch.dtype | None = None) -> GaussianSplat:
        def mv(t: Tensor) -> Tensor:
            return t.to(device=device, dtype=dtype) if dtype is not None else t.to(device)

        return replace(self, means=mv(self.means), quats=mv(self.quats), log_scales=mv(self.log_scales),
                       logit_opacities=mv(self.logit_opacities), sh=mv(self.sh),
                       camera_centers=mv(self.camera_centers), camera_axes=mv(self.camera_axes),
                       meta=dict(self.meta))

    def detach(self) -> GaussianSplat:
        return replace(self, means=self.means.detach(), quats=self.quats.detach(),
                       log_scales=self.log_scales.detach(), logit_opacities=self.logit_opacities.detach(),
                       sh=self.sh.detach(), meta=dict(self.meta))


def ply_property_names(sh_degree: int) -> list[str]:
    """The vertex properties of a 3DGS PLY, in the order viewers expect."""
    n_rest = 3 * ((sh_degree + 1) ** 2 - 1)
    return (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
            + [f"f_rest_{i}" for i in range(n_rest)]
            + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])


def save_ply(splat: GaussianSplat, path: str | Path) -> Path:
    """Write ``splat`` as a binary little-endian 3DGS PLY (atomically)."""
    path = Path(path)
    s = splat.detach().to("cpu", torch.float32)
    n, k = s.num_gaussians, s.sh.shape[1]
    # f_rest is channel-major (all coefficients of R, then G, then B), as the 3DGS reference writes it.
    rest = s.sh[:, 1:, :].transpose(1, 2).reshape(n, 3 * (k - 1))
    data = torch.cat([s.means, torch.zeros(n, 3), s.sh[:, 0, :], rest, s.logit_opacities[:, None],
                      s.log_scales, s.quats], dim=1).numpy().astype("<f4")
    names = ply_property_names(s.sh_degree)
    meta = {"frame": PLY_FRAME, "sh_degree": s.sh_degree, **s.meta}
    header = ["ply", "format binary_little_endian 1.0",
              f"{_META_PREFIX}meta {json.dumps(to_jsonable(meta), separators=(',', ':'))}"]
    for c, a in zip(s.camera_centers.tolist(), s.camera_axes.tolist(), strict=True):
        header.append(f"{_META_PREFIX}camera " + " ".join(f"{v:.7g}" for v in (*c, *a)))
    header += [f"element vertex {n}", *[f"property float {p}" for p in names], "end_header"]
    with atomic_output(path) as tmp, open(tmp, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(np.ascontiguousarray(data).tobytes())
    return path


def load_ply(path: str | Path) -> GaussianSplat:
    """Read a 3DGS PLY (binary little-endian, float vertex properties), e.g. one :func:`save_ply` wrote.

    PLYs from other 3DGS tools load too (without training cameras); extra vertex properties are ignored.
    """
    path = Path(path)
    if not path.is_file():
        raise MissingInputError(f"splat PLY '{path}' does not exist (run `dvc repro splat`)")
    raw = path.read_bytes()
    end = raw.find(b"end_header\n")
    if not raw.startswith(b"ply") or end < 0:
        raise SplatFileError(f"'{path}' is not a PLY file (no 'ply' magic or 'end_header')")
    lines = raw[:end].decode("ascii", errors="replace").splitlines()
    if "format binary_little_endian 1.0" not in lines:
        raise SplatFileError(f"'{path}': only binary_little_endian PLY is supported")
    props: list[str] = []
    n = None
    meta: dict[str, Any] = {}
    cams: list[list[float]] = []
    in_vertex = False
    for line in lines:
        if line.startswith(_META_PREFIX + "meta "):
            meta = json.loads(line[len(_META_PREFIX + "meta "):])
        elif line.startswith(_META_PREFIX + "camera "):
            cams.append([float(v) for v in line.split()[3:]])
        elif line.startswith("element "):
            _, name, count = line.split()
            in_vertex = name == "vertex"
            if in_vertex:
                n = int(count)
            elif n is None:
                raise SplatFileError(f"'{path}': element '{name}' before 'vertex' is not supported")
        elif line.startswith("property ") and in_vertex:
            parts = line.split()
            if parts[1] != "float":
                raise SplatFileError(f"'{path}': vertex property '{parts[-1]}' is {parts[1]}, expected float")
            props.append(parts[2])
    if n is None:
        raise SplatFileError(f"'{path}': no vertex element")
    offset = end + len("end_header\n")
    if len(raw) - offset < 4 * n * len(props):
        raise SplatFileError(f"'{path}' is cut short: {n} vertices of {len(props)} floats need "
                             f"{4 * n * len(props)} bytes after the header, the file has {len(raw) - offset}")
    body = np.frombuffer(raw, dtype="<f4", count=n * len(props), offset=offset)
    table = body.reshape(n, len(props))
    col = {p: i for i, p in enumerate(props)}
    n_rest = len([p for p in props if p.startswith("f_rest_")])
    k = 1 + n_rest // 3
    required = ply_property_names(math.isqrt(k) - 1)
    missing = [p for p in required if p not in col]
    if missing or math.isqrt(k) ** 2 != k:
        raise SplatFileError(f"'{path}' is not a 3DGS PLY: missing properties {missing[:8]}")

    def get(names: list[str]) -> Tensor:
        return torch.from_numpy(np.ascontiguousarray(table[:, [col[p] for p in names]], dtype=np.float32))

    rest = get([f"f_rest_{i}" for i in range(n_rest)]).reshape(n, 3, k - 1).transpose(1, 2)
    sh = torch.cat([get(["f_dc_0", "f_dc_1", "f_dc_2"])[:, None, :], rest], dim=1)
    cam = torch.tensor(cams, dtype=torch.float32).reshape(-1, 6)
    meta.pop("sh_degree", None)
    return GaussianSplat(means=get(["x", "y", "z"]), quats=get(["rot_0", "rot_1", "rot_2", "rot_3"]),
                         log_scales=get(["scale_0", "scale_1", "scale_2"]), logit_opacities=get(["opacity"])[:, 0],
                         sh=sh.contiguous(), camera_centers=cam[:, :3].contiguous(),
                         camera_axes=cam[:, 3:].contiguous(), meta=meta)


def rgb_to_sh0(rgb: Tensor) -> Tensor:
    """DC SH coefficient [..., 3] that renders as ``rgb`` [..., 3] in [0, 1]."""
    return (rgb - 0.5) / SH_C0

