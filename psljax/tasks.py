"""The evaluation tasks, their goal kinds and success radii, and the goal modes of text goals
(paper Sec. 5; REFERENCE.md). Shared by the evaluator, the sweep and the videos."""
from __future__ import annotations

from envs.config import OBJECT_SUCCESS_DISTANCE, TaskConfig

# task -> (episode dataset kind, goal kind)
TASKS = {"imagenav": ("imagenav", "image"), "objectnav": ("objectnav", "text"),
         "instancenav_image": ("instancenav", "image"), "instancenav_text": ("instancenav", "text")}
TASK_NOTES = {"imagenav": "goal image from the agent's own camera; success within 1.0 m of the goal",
              "objectnav": "text goal = category; any instance; success within 0.1 m of a viewpoint",
              "instancenav_image": "goal image from a camera unlike the agent's; one instance; 0.1 m",
              "instancenav_text": "intrinsic + extrinsic description; one instance; 0.1 m"}
GOAL_MODES = ("sei", "text", "nearest")
# A text goal's mode when none is given follows the run's method: ZSON's protocol embeds the raw
# text (its Table 5 row "ZSON+SEI" is then a choice, --goal-mode sei); PSL expands it (SEI).
METHOD_GOAL_MODE = {"zson": "text"}


def check_task(task: str, goal_mode: str | None = None, agent_kind: str | None = None) -> str:
    """The goal mode used for `task` ('image' for image goals; for text goals `goal_mode`, else the
    method's, METHOD_GOAL_MODE for `agent_kind`, default 'sei'); ValueError naming a bad value, or a
    goal mode given for an image-goal task."""
    if task not in TASKS:
        raise ValueError(f"task = {task!r}: expected one of {tuple(TASKS)}")
    if TASKS[task][1] == "image":
        if goal_mode not in (None, "image"):
            text_tasks = tuple(t for t, (_, goal) in TASKS.items() if goal == "text")
            raise ValueError(f"--goal-mode {goal_mode}: task {task} has an image goal; goal modes are for the "
                             f"text-goal tasks {text_tasks}")
        return "image"
    goal_mode = goal_mode or METHOD_GOAL_MODE.get(agent_kind, "sei")
    if goal_mode not in GOAL_MODES:
        raise ValueError(f"goal mode = {goal_mode!r}: expected one of {GOAL_MODES} for the text task {task}")
    return goal_mode


def success_distance(task: str) -> float:
    """Success radius (m): 1.0 to the ImageNav goal, 0.1 to an object viewpoint (REFERENCE.md)."""
    return TaskConfig.success_distance if TASKS[task][0] == "imagenav" else OBJECT_SUCCESS_DISTANCE


def describe() -> str:
    """One line per task: its note and its goal kind or goal modes (`eval.py --list-tasks`)."""
    return "\n".join(f"{task:18s} {note} ("
                     + ("image goal" if TASKS[task][1] == "image" else "goal modes " + ", ".join(GOAL_MODES)) + ")"
                     for task, note in TASK_NOTES.items())
