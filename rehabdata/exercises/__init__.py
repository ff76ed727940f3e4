"""Exercises: reference target(t), trial boundaries, success rules and task strings.

``EXERCISES`` maps exercise names to the integer codes stored in the frame field
``exercise_id``; :func:`generate` yields the trials of one exercise placed in the robot's
:func:`user_workspace`.
"""

from rehabdata.exercises.library import (
    DEFAULTS,
    EXERCISE_NAMES,
    EXERCISES,
    GAME_AREA,
    LEVELS,
    MINJERK_PEAK,
    TASKS,
    Trial,
    TrialScore,
    check_trial_in_workspace,
    exercise_params,
    generate,
)
from rehabdata.exercises.trajectory import minimum_jerk, polyline_distance
from rehabdata.exercises.workspace import Workspace, user_workspace

__all__ = [
    "DEFAULTS",
    "EXERCISES",
    "EXERCISE_NAMES",
    "GAME_AREA",
    "LEVELS",
    "MINJERK_PEAK",
    "TASKS",
    "Trial",
    "TrialScore",
    "Workspace",
    "check_trial_in_workspace",
    "exercise_params",
    "generate",
    "minimum_jerk",
    "polyline_distance",
    "user_workspace",
]
