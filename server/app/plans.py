"""The server's only contact with ``guidance``: capture plans, coverage and coaches (pure functions there)."""

from __future__ import annotations

import json

import numpy as np


def make_plan(start_world_from_cam16: list[float] | None, options: dict):
    """A capture plan anchored at the phone's start pose (WebXR's 'local' space starts at the identity)."""
    from guidance.frames import matrix_from_column_major
    from guidance.plan import make_plan as _make_plan

    start = matrix_from_column_major(start_world_from_cam16) if start_world_from_cam16 else np.eye(4)
    return _make_plan(start, **options)


def plan_to_json(plan) -> str:
    return json.dumps(plan.to_json())


def plan_from_json(text: str):
    from guidance.plan import CapturePlan

    return CapturePlan.from_json(json.loads(text))


def plan_document(plan) -> dict | None:
    return plan.to_json() if plan is not None else None


def coverage(plan, captured_world_from_cam16: list[list[float]]) -> dict:
    """``{"done", "total", "next"}`` of the plan given the poses of the views captured so far."""
    if plan is None:
        return {"done": [], "total": 0, "next": None}
    from guidance.frames import matrix_from_column_major

    mats = [matrix_from_column_major(m) for m in captured_world_from_cam16]
    cov = plan.coverage(mats)
    return {
        "done": [int(i) for i in cov["done"]],
        "total": int(cov["total"]),
        "next": None if cov["next"] is None else int(cov["next"]),
    }


def cell_world_from_cam(plan, index: int) -> np.ndarray:
    for cell in plan.cells:
        if int(cell.index) == int(index):
            return np.asarray(cell.world_from_cam, dtype=np.float64)
    raise KeyError(index)


def new_coach(config: dict):
    from guidance.coach import Coach

    return Coach(**config.get("COACH_OPTIONS", {}))


def coach_from_state(text: str, config: dict):
    from guidance.coach import Coach

    try:
        return Coach.from_state(json.loads(text))
    except Exception:  # a state from an older build: start afresh rather than fail the phone
        return new_coach(config)


def coach_to_state(coach) -> str:
    return json.dumps(coach.to_state())
