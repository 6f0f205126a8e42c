"""Scratch simulation for planners that try actions before they answer (the oracle).

The planning layer lends a scripted planner a :class:`MotionSandbox` factory and a frozen
:class:`~vlmplan.tasks.scene.SceneState` of the live scene: the planner loads the state into a
scene and motion stack of its own and simulates there. The live scene and executor are never
handed out, so no planner can move the robot or read more than the state.
"""

from __future__ import annotations

from vlmplan.motion.executor import ActionOutcome, MotionExecutor
from vlmplan.tasks.scene import Scene, SceneState
from vlmplan.tasks.spec import TaskSpec


class MotionSandbox:
    """A scene and motion stack of a task, for scratch simulation only."""

    def __init__(self, task: TaskSpec) -> None:
        self.scene = Scene(task)
        self._executor = MotionExecutor(self.scene)

    @property
    def release_checks(self) -> bool:
        """The release semantics of the state last loaded (those of the live run)."""
        return self._executor.release_checks

    def load(self, state: SceneState) -> None:
        """Put the sandbox in ``state``: joint positions and velocities, the held object and
        its grip, the live run's release semantics."""
        import mujoco

        scene = self.scene
        scene.data.qpos[:] = state.qpos
        scene.data.qvel[:] = state.qvel
        scene.held = state.held
        self._executor.grip = state.grip  # type: ignore[assignment]
        self._executor.release_checks = state.release_checks
        mujoco.mj_forward(scene.model, scene.data)

    def pick(self, obj: str) -> ActionOutcome:
        return self._executor.pick(obj)

    def place(self, obj: str, x: float, y: float, theta: float) -> ActionOutcome:
        return self._executor.place(obj, x, y, theta)

    def snapshot(self) -> object:
        """The sandbox's state, for :meth:`restore`."""
        return self.scene.snapshot(), self._executor.grip

    def restore(self, snap: object) -> None:
        scene_snap, grip = snap  # type: ignore[misc]
        self.scene.restore(scene_snap)  # type: ignore[has-type]
        self._executor.grip = grip  # type: ignore[has-type]
