"""An interactive 3D inspector of a built safe set, served in the browser by viser.

``python -m pipeline.inspect`` serves, for a built pipeline (paths default to the ``artifacts/`` layout of
params.yaml): the splat in the robot frame, the demo trajectories coloured by split, the goal and the R_ref
frame, the zero-level surface of h in position space at an orientation offset phi (sliders), coloured by
the active term of the min, the evaluation rollouts (raw vs safe, with h along the path), and a draggable
gripper pose with live h, FOV, rho, m_low, the filter's status and action arrow for a nominal twist, and the
splat's rendered view at that pose next to the nearest demo frame.

Convention:
    Poses are ``world_from_eef`` in the robot base frame; quaternions (x, y, z, w) as everywhere in the
    project, converted to viser's (w, x, y, z) only at the viser calls (:func:`_wxyz`). The orientation
    offset of the level set is the grid coordinate phi = Log(R_ref^T R) (:mod:`safeset.schema`).

The runtime package never imports this module (viser is the ``inspect`` extra). The server is headless (a
port, no display) and serves viser's bundled client, so it needs no network access.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import safeset
from safeset.conventions import make_pose, matrix_to_quat, quat_to_matrix, so3_exp, wxyz_to_xyzw, xyzw_to_wxyz
from safeset.runtime import HComponents

log = logging.getLogger(__name__)

SPLIT_COLORS = {"train": (40, 110, 230), "calib": (40, 180, 70), "test": (240, 140, 20)}
TERM_COLORS = {"recog": (230, 120, 20), "low_dim": (60, 120, 240)}  # FOV*rho - tau active / kappa*m_low active
MODE_COLORS = {"raw": (220, 40, 40), "safe": (30, 170, 60)}


@dataclass
class InspectConfig:
    """Inspect a built pipeline in the browser (``python -m pipeline.inspect``)."""

    safeset: Path = Path("artifacts/safeset.zarr")
    """The safe-set artifact (grid.out)."""
    demos: Path = Path("artifacts/demos.zarr")
    """The demo store (demos.out)."""
    splat: Path = Path("artifacts/splat/splat.ply")
    """The splat PLY (splat.out_dir/splat.ply); a missing file shows no splat."""
    rollouts: Path = Path("artifacts/eval/rollouts.json")
    """The evaluate stage's rollouts.json; a missing file shows no rollouts."""
    host: str = "127.0.0.1"
    """Interface to serve on (0.0.0.0 to reach it from other machines)."""
    port: int = 8080
    """Port to serve on."""
    surface_refine: int = 3
    """Samples of the level set per grid step along each position axis."""
    max_gaussians: int = 200_000
    """Show at most this many Gaussians (the most opaque ones)."""
    render_view: bool = True
    """Render the splat's view at the gripper pose (CPU renderer, in a background thread)."""

    def __post_init__(self) -> None:
        if not 1 <= self.surface_refine <= 8:
            raise ValueError(f"surface_refine must be in [1, 8], got {self.surface_refine!r}")
        if not 0 < self.port < 65536:
            raise ValueError(f"port must be in (0, 65536), got {self.port!r}")
        if self.max_gaussians < 1:
            raise ValueError(f"max_gaussians must be >= 1, got {self.max_gaussians!r}")


# ----------------------------------------------------------------------------------------------------------
# Pure functions on arrays


def components(ss: safeset.SafeSet, pos: np.ndarray, quat_xyzw: np.ndarray) -> HComponents:
    """h and its terms at poses pos [N, 3], quat_xyzw [N, 4] (unit or not): the runtime's own arithmetic."""
    q = np.atleast_2d(np.asarray(quat_xyzw, dtype=np.float64))
    return ss.components_batch(np.atleast_2d(np.asarray(pos, dtype=np.float64)),
                               q / np.linalg.norm(q, axis=1, keepdims=True))


def level_set_points(ss: safeset.SafeSet, phi: np.ndarray, refine: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Boundary samples of {h >= 0} in position space at orientation R_ref Exp(phi), phi [3] (rad).

    Samples the grid's position box ``refine`` times per step; a sample is on the boundary when h >= 0 there
    and h < 0 at one of its 6 neighbours (or it lies on the box's face).

    Returns:
        (points [M, 3], recog_active [M] bool: which term of the min is active there).
    """
    lo = np.asarray(ss.axes.lower[:3], np.float64)
    st = np.asarray(ss.axes.step[:3], np.float64) / refine
    n = [(int(s) - 1) * refine + 1 for s in ss.axes.shape[:3]]
    axes = [lo[i] + st[i] * np.arange(n[i]) for i in range(3)]
    P = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    xi = np.concatenate([P, np.broadcast_to(np.asarray(phi, np.float64), (len(P), 3))], axis=1)
    inside = (ss.h_xi_batch(xi) >= 0).reshape(n)
    pad = np.pad(inside, 1, constant_values=False)
    core = pad[1:-1, 1:-1, 1:-1]
    edge = np.zeros_like(core)
    for ax in range(3):
        for sh in (-1, 1):
            edge |= ~np.roll(pad, sh, axis=ax)[1:-1, 1:-1, 1:-1]
    pts = P[(core & edge).reshape(-1)]
    if len(pts) == 0:
        return pts, np.zeros(0, bool)
    q = matrix_to_quat(ss.world_from_ref @ so3_exp(np.asarray(phi, np.float64)))
    return pts, components(ss, pts, np.tile(q, (len(pts), 1))).recog_active


def splat_arrays(splat: Any, max_gaussians: int) -> dict[str, np.ndarray]:
    """viser's Gaussian arrays from a :class:`pipeline.splat.GaussianSplat`: the most opaque ``max_gaussians``.

    Returns centers [N, 3], covariances [N, 3, 3] (R diag(s^2) R^T), rgbs [N, 3] in [0, 1] (the DC term),
    opacities [N, 1].
    """
    from pipeline.splat.model import SH_C0

    op = splat.opacities.detach().cpu().numpy().astype(np.float32)
    keep = np.argsort(-op)[:max_gaussians]
    means = splat.means.detach().cpu().numpy()[keep].astype(np.float32)
    R = quat_to_matrix(wxyz_to_xyzw(splat.quats.detach().cpu().numpy()[keep]))  # normalizes
    s2 = np.exp(2.0 * splat.log_scales.detach().cpu().numpy()[keep].astype(np.float64))
    cov = np.einsum("nij,nj,nkj->nik", R, s2, R).astype(np.float32)
    rgb = np.clip(0.5 + SH_C0 * splat.sh.detach().cpu().numpy()[keep, 0, :], 0.0, 1.0).astype(np.float32)
    return {"centers": means, "covariances": cov, "rgbs": rgb, "opacities": op[keep, None]}


def _wxyz(quat_xyzw: np.ndarray) -> tuple[float, float, float, float]:
    return tuple(float(v) for v in xyzw_to_wxyz(quat_xyzw))  # type: ignore[return-value]


def _xyzw(wxyz: Any) -> np.ndarray:
    q = wxyz_to_xyzw(np.asarray(wxyz, np.float64))
    return q / np.linalg.norm(q)


def _segments(points: np.ndarray) -> np.ndarray:  # [T, 3] -> [T - 1, 2, 3]
    return np.stack([points[:-1], points[1:]], axis=1)


# ----------------------------------------------------------------------------------------------------------
# The server


@dataclass
class Readout:
    """What the GUI reports at the gripper pose (the last update)."""

    pos: np.ndarray = field(default_factory=lambda: np.zeros(3))
    quat_xyzw: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0]))
    h: float = float("nan")
    fov: float = float("nan")
    rho: float = float("nan")
    m_low: float = float("nan")
    status: str = ""
    u: np.ndarray = field(default_factory=lambda: np.zeros(6))
    nearest_demo: tuple[str, int] = ("", -1)


class Inspector:
    """The viser server and its scene for one built pipeline. ``close()`` stops it."""

    def __init__(self, cfg: InspectConfig) -> None:
        import viser

        from pipeline.demo_store import read_demo_store

        t0 = time.perf_counter()
        self.cfg = cfg
        self.ss = safeset.load(cfg.safeset)
        self.ds = read_demo_store(cfg.demos)
        self.server = viser.ViserServer(host=cfg.host, port=cfg.port, label="safeset inspector", verbose=False)
        self.port = self.server.get_port()
        self.readout = Readout()
        self.gui: dict[str, Any] = {}
        self._lock = threading.Lock()
        self._render_pose: np.ndarray | None = None
        self._render_event = threading.Event()
        self._closed = False
        self.renderer: Any = None
        self.rendered: np.ndarray | None = None  # [H, W, 3] uint8, the last rendered view
        self.server.scene.set_up_direction("+z")
        g = self.ss.goal_position
        self.server.initial_camera.position = tuple(g + np.array([-0.45, -0.45, 0.4]))
        self.server.initial_camera.look_at = tuple(g + np.array([0.0, 0.0, 0.08]))
        self._add_splat()
        self._add_demos()
        self._add_goal()
        self._add_level_set_gui()
        self._add_rollouts()
        self._add_gripper()
        if self.renderer is not None:  # started last: its first render compiles numba kernels
            threading.Thread(target=self._render_loop, daemon=True, name="inspect-render").start()
        self.load_seconds = time.perf_counter() - t0
        log.info("inspector ready at http://%s:%d (%.1f s)", cfg.host, self.port, self.load_seconds)

    # -- scene pieces ------------------------------------------------------------------------------------

    def _add_splat(self) -> None:
        if not Path(self.cfg.splat).exists():
            log.warning("no splat at %s: showing none", self.cfg.splat)
            return
        from pipeline.splat import SplatRenderer, load_ply

        splat = load_ply(self.cfg.splat)
        self.server.scene.add_gaussian_splats("/splat", **splat_arrays(splat, self.cfg.max_gaussians))
        if self.cfg.render_view:
            self.renderer = SplatRenderer(splat, backend="cpu", max_batch=1)

    def _add_demos(self) -> None:
        with self.server.gui.add_folder("Demos"):
            for split, color in SPLIT_COLORS.items():
                names = self.ds.split(split)
                segs = [_segments(self.ds.episode(n).world_from_eef[:, :3, 3]) for n in names]
                segs = [s for s in segs if len(s)]
                if not segs:
                    continue
                self.server.scene.add_line_segments(f"/demos/{split}", np.concatenate(segs).astype(np.float32),
                                                    color, thickness=2.0, thickness_units="screen")
                cb = self.server.gui.add_checkbox(f"{split} ({len(names)})", True)
                self.gui[f"demos_{split}"] = cb

                @cb.on_update
                def _(_ev: Any, split: str = split, cb: Any = cb) -> None:
                    self.server.scene["/demos/" + split].visible = cb.value  # type: ignore[index]

        self._frames = [(e.name, i, T) for e in self.ds.episodes for i, T in enumerate(e.world_from_eef)]
        self._frame_pos = np.stack([T[:3, 3] for _, _, T in self._frames])
        self._frame_z = np.stack([T[:3, 2] for _, _, T in self._frames])

    def _add_goal(self) -> None:
        g = self.ss.goal_position
        R = self.ds.world_from_goal[:3, :3] if self.ds.world_from_goal is not None else np.eye(3)
        self.server.scene.add_frame("/goal", axes_length=0.06, axes_radius=0.004, position=g,
                                    wxyz=_wxyz(matrix_to_quat(R)))
        self.server.scene.add_label("/goal/label", "goal")
        self.server.scene.add_frame("/R_ref", axes_length=0.1, axes_radius=0.003, position=g + [0, 0, 0.15],
                                    wxyz=_wxyz(self.ss.reference_quat_xyzw), origin_color=(200, 0, 200))
        self.server.scene.add_label("/R_ref/label", "R_ref")

    def _add_level_set_gui(self) -> None:
        lim = float(np.degrees(-self.ss.axes.lower[3]))
        with self.server.gui.add_folder("Zero level set of h"):
            self.gui["surface_md"] = self.server.gui.add_markdown(
                "orange: FOV·ρ − τ active, blue: κ·m_low active")
            self.gui["phi"] = [self.server.gui.add_slider(f"φ{a} offset (deg)", -lim, lim, 1.0, 0.0) for a in "xyz"]
            self.gui["surface_show"] = self.server.gui.add_checkbox("show surface", True)
        for s in self.gui["phi"]:
            s.on_update(lambda _ev: self.update_level_set())
        self.gui["surface_show"].on_update(lambda _ev: self.update_level_set())
        self.update_level_set()

    def update_level_set(self) -> int:
        """Redraw the level set at the sliders' phi; returns the number of boundary samples."""
        phi = np.radians([s.value for s in self.gui["phi"]])
        pts, rec = level_set_points(self.ss, phi, self.cfg.surface_refine)
        colors = np.where(rec[:, None], TERM_COLORS["recog"], TERM_COLORS["low_dim"]).astype(np.uint8)
        if len(pts) == 0:
            pts, colors = np.zeros((1, 3)), np.zeros((1, 3), np.uint8)
        size = float(min(self.ss.axes.step[:3])) / self.cfg.surface_refine * 0.6
        self.server.scene.add_point_cloud("/level_set", pts.astype(np.float32), colors, point_size=size,
                                          point_shape="rounded", visible=bool(self.gui["surface_show"].value))
        self.gui["surface_md"].content = (f"{len(pts)} boundary samples · orange: FOV·ρ − τ active ({int(rec.sum())}),"
                                          f" blue: κ·m_low active ({int((~rec).sum())})")
        return len(pts)

    def _add_rollouts(self) -> None:
        path = Path(self.cfg.rollouts)
        self.rollouts: dict[str, Any] = {}
        if not path.exists():
            log.warning("no rollouts at %s: showing none", path)
            return
        self.rollouts = json.loads(path.read_text())["rollouts"]
        conds = list(self.rollouts)
        with self.server.gui.add_folder("Rollouts (raw vs safe)"):
            cond = self.server.gui.add_dropdown("condition", conds, initial_value=conds[0])
            n = max(len(self.rollouts[conds[0]].get("raw", [])), 1)
            idx = self.server.gui.add_slider("rollout", 0, n - 1, 1, 0)
            step = self.server.gui.add_slider("step", 0, 60, 1, 0)
            play = self.server.gui.add_button("play")
            info = self.server.gui.add_markdown("")
        self.gui.update(rollout_condition=cond, rollout_index=idx, rollout_step=step, rollout_info=info)
        self._plot: Any = None

        def redraw(_ev: Any = None) -> None:
            self.show_rollout(cond.value, int(idx.value), int(step.value))

        cond.on_update(redraw)
        idx.on_update(redraw)
        step.on_update(redraw)

        @play.on_click
        def _(_ev: Any) -> None:
            def run() -> None:
                for s in range(int(step.max) + 1):
                    step.value = s
                    time.sleep(0.1)
            threading.Thread(target=run, daemon=True).start()

        redraw()

    def show_rollout(self, cond: str, i: int, step: int) -> None:
        """Draw rollout ``i`` of condition ``cond`` in its raw and safe modes up to ``step``, and h vs step."""
        import viser.uplot as uplot

        recs = {m: self.rollouts[cond][m][i] for m in ("raw", "safe") if i < len(self.rollouts[cond].get(m, []))}
        lines, hs = [], {}
        T = max((len(r["h"]) for r in recs.values()), default=1)
        self.gui["rollout_step"].max = max(T - 1, 1)
        for mode, r in recs.items():
            h = np.asarray(r["h"], np.float64)
            hs[mode] = h
            if "path" not in r:
                continue
            P = np.asarray(r["path"], np.float64)
            self.server.scene.add_line_segments(f"/rollouts/{mode}", _segments(P).astype(np.float32),
                                                MODE_COLORS[mode], thickness=3.0, thickness_units="screen")
            k = min(step, len(P) - 1)
            self.server.scene.add_icosphere(f"/rollouts/{mode}_now", 0.008, MODE_COLORS[mode], position=P[k])
            lines.append(f"{mode}: h = {h[min(step, len(h) - 1)]:+.3f} at step {k}, "
                         f"{'success' if r['success'] else 'failure'}, status {r['status'][min(k, len(r['status']) - 1)]}")
        if not lines:
            lines.append("rollouts.json holds no paths (re-run `dvc repro evaluate` to record them): h only")
        self.gui["rollout_info"].content = "  \n".join(lines)
        x = np.arange(T, dtype=np.float64)
        data = [x] + [np.pad(hs.get(m, np.full(T, np.nan)), (0, T - len(hs.get(m, []))), constant_values=np.nan)
                      if m in hs else np.full(T, np.nan) for m in ("raw", "safe")]
        data.append(np.zeros(T))
        series = (uplot.Series(label="step"), uplot.Series(label="h raw", stroke="red", width=2),
                  uplot.Series(label="h safe", stroke="green", width=2), uplot.Series(label="0", stroke="gray", width=1))
        if self._plot is not None:
            self._plot.remove()
        self._plot = self.server.gui.add_uplot(tuple(data), series, title="h along the rollout", aspect=1.6)

    def _add_gripper(self) -> None:
        ep = self.ds.episode(self.ds.test[0] if self.ds.test else self.ds.episodes[0].name)
        T0 = ep.world_from_eef[len(ep.world_from_eef) // 2]
        q0 = matrix_to_quat(T0[:3, :3])
        self.gizmo = self.server.scene.add_transform_controls("/gripper", scale=0.12, position=T0[:3, 3],
                                                              wxyz=_wxyz(q0))
        cam = self.ss.camera
        ec = np.asarray(cam["eef_from_cam"], np.float64)
        K = np.asarray(cam["K"], np.float64)
        W, H = int(cam["width"]), int(cam["height"])
        self.server.scene.add_frame("/gripper/eef", axes_length=0.04, axes_radius=0.002)
        self.server.scene.add_camera_frustum("/gripper/cam", fov=float(2 * np.arctan(H / (2 * K[1, 1]))),
                                             aspect=W / H, scale=0.04, color=(30, 30, 30), position=ec[:3, 3],
                                             wxyz=_wxyz(matrix_to_quat(ec[:3, :3])))
        with self.server.gui.add_folder("Gripper pose"):
            self.gui["readout"] = self.server.gui.add_markdown("")
            self.gui["v"] = self.server.gui.add_vector3("nominal v (m/s)", (0.0, 0.0, -0.1), step=0.01)
            self.gui["w"] = self.server.gui.add_vector3("nominal ω (rad/s)", (0.0, 0.0, 0.0), step=0.05)
            blank = np.zeros((H, 2 * W + 4, 3), np.uint8)
            self.gui["views"] = self.server.gui.add_image(blank, label="splat view | nearest demo frame")
        self.gizmo.on_update(lambda _ev: self.set_pose(np.asarray(self.gizmo.position),
                                                       _xyzw(self.gizmo.wxyz), move_gizmo=False))
        self.gui["v"].on_update(lambda _ev: self.set_pose(self.readout.pos, self.readout.quat_xyzw, move_gizmo=False))
        self.gui["w"].on_update(lambda _ev: self.set_pose(self.readout.pos, self.readout.quat_xyzw, move_gizmo=False))
        self.set_pose(T0[:3, 3], q0, move_gizmo=False)

    # -- the live pose -----------------------------------------------------------------------------------

    def set_pose(self, pos: np.ndarray, quat_xyzw: np.ndarray, move_gizmo: bool = True) -> Readout:
        """Move the gripper to (pos [3], quat_xyzw [4]) and update the readout, arrow and views."""
        pos = np.asarray(pos, np.float64)
        q = np.asarray(quat_xyzw, np.float64) / np.linalg.norm(quat_xyzw)
        with self._lock:
            if move_gizmo:
                self.gizmo.position, self.gizmo.wxyz = pos, _wxyz(q)
            c = components(self.ss, pos[None], q[None])
            u_nom = np.concatenate([np.asarray(self.gui["v"].value, float), np.asarray(self.gui["w"].value, float)])
            res = self.ss.filter(pos, q, u_nom)
            T = make_pose(quat_to_matrix(q), pos)
            d = np.linalg.norm(self._frame_pos - pos, axis=1) + 0.1 * np.arccos(np.clip(self._frame_z @ T[:3, 2], -1, 1))
            k = int(np.argmin(d))
            self.readout = Readout(pos=pos, quat_xyzw=q, h=float(c.h[0]), fov=float(c.fov[0]), rho=float(c.rho[0]),
                                   m_low=float(c.m_low[0]), status=str(res.status), u=np.asarray(res.u),
                                   nearest_demo=(self._frames[k][0], self._frames[k][1]))
            r = self.readout
            where = "" if c.on_grid[0] and c.on_support[0] else (" (off the grid)" if not c.on_grid[0]
                                                                  else " (off the support)")
            term = "FOV·ρ − τ" if c.recog_active[0] else "κ·m_low"
            self.gui["readout"].content = (
                f"**h = {r.h:+.4f}**{where} · active: {term}  \n"
                f"FOV = {r.fov:.3f} · ρ (RECOG) = {r.rho:.3f} · m_low = {r.m_low:+.3f}  \n"
                f"τ = {self.ss.tau:.3f} · κ = {self.ss.kappa:.3f}  \n"
                f"filter: **{r.status}** · u = [{', '.join(f'{x:+.3f}' for x in r.u)}]  \n"
                f"nearest demo frame: {r.nearest_demo[0]} #{r.nearest_demo[1]}")
            scale = 0.5  # metres of arrow per m/s
            segs = np.array([[pos, pos + scale * u_nom[:3]], [pos, pos + scale * r.u[:3]]], np.float32)
            cols = np.array([[[150, 150, 150]] * 2, [[0, 200, 255]] * 2], np.uint8)
            self.server.scene.add_line_segments("/action", segs, cols, thickness=4.0, thickness_units="screen")
            self._render_pose = T @ np.asarray(self.ss.camera["eef_from_cam"], np.float64)
            self._render_event.set()
            return r

    def _render_loop(self) -> None:
        cam = self.ss.camera
        K = np.asarray(cam["K"], np.float64)
        W, H = int(cam["width"]), int(cam["height"])
        while not self._closed:
            if not self._render_event.wait(0.5):
                continue
            self._render_event.clear()
            pose = self._render_pose
            if pose is None or self.renderer is None:
                continue
            try:
                img = self.renderer.render_uint8(pose[None], K, W, H)[0]
            except Exception:  # a render failure must not take the server down
                log.exception("splat render failed")
                continue
            name, i = self.readout.nearest_demo
            demo = self.ds.episode(name).images[i] if name else np.zeros_like(img)
            if demo.shape != img.shape:
                demo = np.zeros_like(img)
            self.rendered = img
            gap = np.full((H, 4, 3), 255, np.uint8)
            if not self._closed:
                self.gui["views"].image = np.concatenate([img, gap, demo], axis=1)

    def close(self) -> None:
        """Stop the server and the render thread."""
        self._closed = True
        self._render_event.set()
        self.server.stop()


def run(cfg: InspectConfig) -> Inspector:
    """Build the scene and start serving (returns at once; the server runs in its own threads)."""
    return Inspector(cfg)


def serve(cfg: InspectConfig) -> None:
    """Serve until interrupted."""
    insp = run(cfg)
    print(f"safeset inspector: http://{cfg.host}:{insp.port}  (loaded in {insp.load_seconds:.1f} s; Ctrl-C stops)")
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        insp.close()



if __name__ == "__main__":
    import sys

    import tyro

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s", stream=sys.stderr)
    serve(tyro.cli(InspectConfig, description=__doc__.splitlines()[0]))
