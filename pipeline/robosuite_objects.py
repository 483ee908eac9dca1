"""Distractors on robosuite Lift's table: the evaluate stage's cluttered and novel-object conditions.

robosuite's Lift has one cube. :class:`LiftWithDistractors` is Lift with extra objects on the table, each placed at
every reset by the environment's own generator (so an evaluation seed fixes them), on a ring around the cube:

- ``cube``: a second cube of the task cube's shape and size, green wood instead of red (the paper's "cluttered");
- ``can``, ``lemon``, ``bottle``: robosuite's own meshes, objects no demo showed (the paper's "novel objects").

The ring (:data:`RING`, metres from the cube's centre) keeps every distractor clear of the open fingers at the grasp
and inside the eye-in-hand camera's view of the approach; distractors keep :data:`MIN_SEPARATION` from each other.
Success stays Lift's own check: the *task* cube lifted (lifting the distractor cube is no success).

Convention: robosuite's free joints take (x, y, z, qw, qx, qy, qz); distractors stand upright, turned about the
vertical by a uniform angle.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from safeset.errors import ConfigError

RING = (0.08, 0.14)  # distance (m) of a distractor's centre from the task cube's centre
MIN_SEPARATION = 0.07  # between two distractors' centres (m)
DISTRACTORS = ("cube", "can", "lemon", "bottle")
ENV_NAME = "LiftWithDistractors"


GRIPPER_OPEN_CMD = -1.0  # robomimic's gripper action: -1 open, +1 closed
SETTLE_STEPS = 40  # control steps at most for the fingers to open from robosuite's reset


def settle_gripper(env: Any, obs: dict, max_steps: int = SETTLE_STEPS) -> dict:
    """Hold the arm still (zero OSC_POSE delta) with the gripper opening until the finger joints stop moving, at
    most ``max_steps`` control steps; returns the last observation (``obs`` if no step was taken). robosuite resets
    the fingers half open, about where they stop when they close on Lift's cube, so a policy observing the finger
    joints would take the start for a grasp: the demos and evaluate's starts both settle first."""
    for _ in range(max_steps):
        before = np.asarray(obs["robot0_gripper_qpos"], float)
        make_current(env)
        obs, _, _, _ = env.step(np.concatenate([np.zeros(6), [GRIPPER_OPEN_CMD]]))
        if np.abs(np.asarray(obs["robot0_gripper_qpos"], float) - before).max() < 1e-4:
            break
    return obs


def check_distractors(names: tuple[str, ...] | list[str], where: str) -> tuple[str, ...]:
    """The names as a tuple, or one ConfigError naming ``where`` and the unknown name."""
    bad = [n for n in names if n not in DISTRACTORS]
    if bad:
        raise ConfigError(f"{where}: unknown distractor(s) {bad}; choose from {list(DISTRACTORS)}")
    return tuple(names)


def _make_object(kind: str, name: str, rng: np.random.Generator) -> Any:
    from robosuite.models.objects import BottleObject, BoxObject, CanObject, LemonObject
    from robosuite.utils.mjcf_utils import CustomMaterial

    if kind == "cube":  # Lift's own cube (size range, material settings), in green wood
        green = CustomMaterial(texture="WoodGreen", tex_name=f"{name}_tex", mat_name=f"{name}_mat",
                               tex_attrib={"type": "cube"},
                               mat_attrib={"texrepeat": "1 1", "specular": "0.4", "shininess": "0.1"})
        return BoxObject(name=name, size_min=[0.020, 0.020, 0.020], size_max=[0.022, 0.022, 0.022],
                         rgba=[0, 1, 0, 1], material=green, rng=rng)
    return {"can": CanObject, "lemon": LemonObject, "bottle": BottleObject}[kind](name=name)


def _register() -> type:
    """Define (once) the Lift subclass; robosuite registers an environment class by its name when it is defined."""
    from robosuite.environments.base import REGISTERED_ENVS

    if ENV_NAME in REGISTERED_ENVS:
        return REGISTERED_ENVS[ENV_NAME]
    from robosuite.environments.manipulation.lift import Lift
    from robosuite.models.tasks import ManipulationTask

    class LiftWithDistractors(Lift):
        """Lift with ``distractors`` (names from :data:`DISTRACTORS`) placed on a ring around the cube."""

        def __init__(self, *args: Any, distractors: tuple[str, ...] = (), **kwargs: Any) -> None:
            self.distractor_kinds = check_distractors(distractors, "robosuite distractors")
            super().__init__(*args, **kwargs)

        def _load_model(self) -> None:
            super()._load_model()
            # Their own generator (a distractor cube draws its size): the env's, which places the cube and the
            # robot, stays as plain Lift's, so a seed gives the same start with and without distractors.
            self.distractors = [_make_object(k, f"distractor{i}_{k}", np.random.default_rng(i))
                                for i, k in enumerate(self.distractor_kinds)]
            if self.distractors:
                self.model = ManipulationTask(mujoco_arena=self.model.mujoco_arena,
                                              mujoco_robots=[r.robot_model for r in self.robots],
                                              mujoco_objects=[self.cube, *self.distractors])

        def _reset_internal(self) -> None:
            super()._reset_internal()  # the robot, then the cube where Lift's sampler puts it
            if not self.distractors or self.deterministic_reset:
                return
            cube = np.asarray(self.sim.data.get_joint_qpos(self.cube.joints[0])[:3], float)
            table_z = float(self.table_offset[2])
            placed: list[np.ndarray] = []
            for obj in self.distractors:
                for _ in range(100):
                    r, a = self.rng.uniform(*RING), self.rng.uniform(0, 2 * np.pi)
                    xy = cube[:2] + r * np.array([np.cos(a), np.sin(a)])
                    if all(np.linalg.norm(xy - p) >= MIN_SEPARATION for p in placed):
                        break
                else:
                    raise RuntimeError(f"robosuite distractors: no place for {obj.name} on the ring {RING} m "
                                       f"{MIN_SEPARATION} m from the others")
                placed.append(xy)
                yaw = self.rng.uniform(0, 2 * np.pi)
                z = table_z - float(obj.bottom_offset[2]) + 0.002
                self.sim.data.set_joint_qpos(obj.joints[0], np.array([*xy, z, np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]))
            self.sim.forward()

    return LiftWithDistractors


def make_lift(distractors: tuple[str, ...], **kwargs: Any) -> Any:
    """robosuite.make of Lift (no distractors) or of :class:`LiftWithDistractors` with ``distractors``."""
    import robosuite

    if not distractors:
        return robosuite.make("Lift", **kwargs)
    _register()
    return robosuite.make(ENV_NAME, distractors=tuple(distractors), **kwargs)


def render(env: Any, **kwargs: Any) -> np.ndarray:
    """``env.sim.render(**kwargs)`` in ``env``'s own GL context. robosuite makes an offscreen context current only
    when it creates it, so with several environments in one process (evaluate's worlds, one per set of
    distractors) a render would otherwise draw the last-created environment's scene."""
    make_current(env)
    return env.sim.render(**kwargs)


def close(env: Any) -> None:
    """``env.close()`` with its own GL context current. MuJoCo frees a rendering context's GL objects in whichever
    context is current, so freeing one while another environment's is current deletes that one's buffers, and it
    renders garbage from then on."""
    make_current(env)
    env.close()


def make_current(env: Any) -> None:
    """Make ``env``'s offscreen GL context current (before robosuite renders its camera observations in a step or a
    reset): another environment's context, or none after another environment freed its own, may be current."""
    ctx = getattr(env.sim, "_render_context_offscreen", None)
    if ctx is not None:
        ctx.gl_ctx.make_current()
