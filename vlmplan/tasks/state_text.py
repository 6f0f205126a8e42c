"""The state text of the prompt, read from the live MuJoCo state (``protocol.md``, Prompts)."""

from __future__ import annotations

from vlmplan.tasks.scene import Scene

STATE_HEADER = "The current state of the environment is:"


def _num(v: float) -> str:
    s = f"{v:.3f}"
    return "0.000" if s == "-0.000" else s


def state_text(scene: Scene) -> str:
    """One line per object (centre x, y, z; its own size along x and y; yaw), per receptacle,
    and what the robot holds. Metres and radians, three decimals."""
    lines = [STATE_HEADER]
    for spec in scene.task.objects:
        pose = scene.object_pose(spec.name)
        x, y, z = pose.pos
        lines.append(
            f"- {spec.name}: position ({_num(x)}, {_num(y)}, {_num(z)}), "
            f"size along x and y ({_num(spec.size[0])}, {_num(spec.size[1])}), yaw {_num(pose.yaw)}"
        )
    lines.extend(rec.describe() for rec in scene.task.receptacles)
    lines.append(
        f"The robot is holding {scene.held}." if scene.held else "The robot is holding nothing."
    )
    return "\n".join(lines)


def domain_description(scene: Scene) -> str:
    """``{domain_desc}``: the task's description, a blank line, then the current state."""
    return scene.task.description().rstrip("\n") + "\n\n" + state_text(scene)
