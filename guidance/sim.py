"""A simulated phone (or robot) that follows guidance, so the coach can be shown to converge without a person.

The *person* model reads the primary instruction after a reaction delay and moves in that direction in their own
horizontal frame at a speed proportional to the amount shown (a delayed proportional controller, which is what makes
real people overshoot), with a per-movement misjudgement of distances, a few degrees of direction error, limited
acceleration, a pivot behind the phone when turning (the body turns, not the phone), and hand tremor. On top, the AR
tracker reports the pose with white jitter (about 1 cm and 0.3 degrees RMS) and a slow random-walk drift. The
*robot* model integrates the instruction's velocity set-point instead. Everything is deterministic for a seed.

Poses are the phone's ``world_from_cam`` 4x4 (OpenGL camera, y-up world, metres).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from guidance.coach import ACTION_AXIS, _attitude
from guidance.frames import as_matrix4
from guidance.rotations import rotation_about_axis

_MOVES = {
    "move_right": ("right", 1.0),
    "move_left": ("right", -1.0),
    "move_up": ("up", 1.0),
    "move_down": ("up", -1.0),
    "move_forward": ("forward", 1.0),
    "move_back": ("forward", -1.0),
}
_ROTS = {
    "turn_left": (0, 1.0),
    "turn_right": (0, -1.0),
    "tilt_up": (1, 1.0),
    "tilt_down": (1, -1.0),
    "roll_left": (2, 1.0),
    "roll_right": (2, -1.0),
}


class SimulatedDevice:
    """A phone held by a simulated person (``mode="person"``) or carried by a robot (``mode="robot"``).

    ``step(instruction, dt)`` advances time by ``dt`` seconds with ``instruction`` (a coach reply) just shown and
    returns the pose the AR tracker reports afterwards; ``true_world_from_cam`` is where the phone really is.
    """

    def __init__(
        self,
        start_world_from_cam,
        seed: int = 0,
        *,
        mode: str = "person",
        reaction_s: float | None = None,
        gain: float | None = None,
        max_speed_mps: float = 0.6,
        max_rate_dps: float = 60.0,
        response_s: float = 0.15,
        distance_misjudgement: float = 0.25,
        direction_error_deg: float = 8.0,
        pivot_m: float = 0.25,
        tremor_m: float = 0.002,
        tremor_deg: float = 0.1,
        jitter_m: float = 0.01,
        jitter_deg: float = 0.3,
        drift_m_per_sqrt_s: float = 0.002,
        drift_deg_per_sqrt_s: float = 0.03,
    ):
        if mode not in ("person", "robot"):
            raise ValueError('mode must be "person" or "robot"')
        self.rng = np.random.default_rng(seed)
        rng = self.rng
        self.mode = mode
        self.reaction_s = float(reaction_s if reaction_s is not None else rng.uniform(0.2, 0.4))
        self.gain = float(gain if gain is not None else rng.uniform(1.0, 2.0))
        self.max_speed_mps, self.max_rate_dps, self.response_s = max_speed_mps, max_rate_dps, response_s
        self.distance_misjudgement, self.direction_error_deg = distance_misjudgement, direction_error_deg
        self.pivot_m, self.tremor_m, self.tremor_deg = pivot_m, tremor_m, tremor_deg
        self.jitter_m, self.jitter_deg = jitter_m, jitter_deg
        self.drift_m, self.drift_deg = drift_m_per_sqrt_s, drift_deg_per_sqrt_s
        self.t = 0.0
        self._pose = as_matrix4(start_world_from_cam).copy()  # body pose (true, without tremor)
        self._vel = np.zeros(3)  # world linear velocity (m/s)
        self._rates = np.zeros(3)  # turn, tilt, roll rates (deg/s) / robot: camera angular velocity (deg/s)
        self._seen: deque = deque()  # (time shown, instruction)
        self._current: dict | None = None  # instruction being acted on
        self._axis: str | None = None
        self._scale = 1.0
        self._dir_err = 0.0
        self._tremor = np.zeros(6)
        self._drift_p = np.zeros(3)
        self._drift_R = np.eye(3)
        self.path_m = 0.0

    # -- poses ---------------------------------------------------------------------------------------------------------
    @property
    def true_world_from_cam(self) -> np.ndarray:
        """Where the phone really is (body pose plus hand tremor)."""
        M = self._pose.copy()
        tr = self._tremor
        M[:3, 3] += tr[:3]
        M[:3, :3] = rotation_about_axis(tr[3:], math.radians(float(np.linalg.norm(tr[3:])))) @ M[:3, :3]
        return M

    def reported_world_from_cam(self) -> np.ndarray:
        """What the AR tracker reports now: drift applied to the true pose, plus white jitter (fresh each call)."""
        M = self.true_world_from_cam
        out = np.eye(4)
        jr = self.rng.normal(size=3) * (math.radians(self.jitter_deg) / math.sqrt(3.0))
        Rj = rotation_about_axis(jr, float(np.linalg.norm(jr)))
        out[:3, :3] = Rj @ self._drift_R @ M[:3, :3]
        out[:3, 3] = self._drift_R @ M[:3, 3] + self._drift_p + self.rng.normal(size=3) * (self.jitter_m / math.sqrt(3))
        return out

    # -- dynamics ------------------------------------------------------------------------------------------------------
    def step(self, instruction: dict | None, dt: float) -> np.ndarray:
        """Show ``instruction``, let ``dt`` seconds pass, return the reported pose."""
        dt = float(dt)
        if self.mode == "robot":
            self._robot(instruction, dt)
        else:
            self._person(instruction, dt)
        self._noise(dt)
        self.t += dt
        return self.reported_world_from_cam()

    def _noise(self, dt: float) -> None:
        rng = self.rng
        # tremor: an Ornstein-Uhlenbeck offset with a 0.3 s time constant
        k = math.exp(-dt / 0.3)
        sd = np.array([self.tremor_m] * 3 + [self.tremor_deg] * 3) / math.sqrt(3.0)
        self._tremor = self._tremor * k + rng.normal(size=6) * sd * math.sqrt(1.0 - k * k)
        # tracker drift: a random walk in position and orientation
        self._drift_p += rng.normal(size=3) * self.drift_m * math.sqrt(dt) / math.sqrt(3.0)
        w = rng.normal(size=3) * math.radians(self.drift_deg) * math.sqrt(dt) / math.sqrt(3.0)
        self._drift_R = rotation_about_axis(w, float(np.linalg.norm(w))) @ self._drift_R

    def _person(self, instruction, dt: float) -> None:
        if instruction is not None:
            self._seen.append((self.t, instruction))
        while self._seen and self._seen[0][0] <= self.t - self.reaction_s:
            self._current = self._seen.popleft()[1]
        want_v = np.zeros(3)
        want_r = np.zeros(3)
        step = self._current["steps"][0] if self._current and self._current.get("steps") else None
        action = step["action"] if step else "hold"
        if action in ACTION_AXIS:
            assert step is not None  # "hold" (no step) moves no axis
            axis = ACTION_AXIS[action]
            if axis != self._axis:  # a new movement: new misjudgement and direction error
                self._axis = axis
                self._scale = float(math.exp(self.rng.normal(0.0, self.distance_misjudgement)))
                self._dir_err = math.radians(float(self.rng.normal(0.0, self.direction_error_deg)))
            amount = float(step["amount"]) * self._scale
            hx, hz, *_ = _attitude(self._pose[:3, :3].ravel().tolist())
            if action in _MOVES:
                name, sign = _MOVES[action]
                speed = min(self.max_speed_mps, self.gain * amount / 100.0)
                if name == "up":
                    d = np.array([math.sin(self._dir_err) * -hz, math.cos(self._dir_err), math.sin(self._dir_err) * hx])
                else:
                    base = math.atan2(hx, hz) + (-math.pi / 2 if name == "right" else 0.0)
                    a = base + self._dir_err
                    d = np.array([math.sin(a), 0.0, math.cos(a)])
                want_v = d * sign * speed
            else:
                i, sign = _ROTS[action]
                want_r[i] = sign * min(self.max_rate_dps, self.gain * amount)
        else:
            self._axis = None
        k = 1.0 - math.exp(-dt / self.response_s)
        self._vel += (want_v - self._vel) * k
        self._rates += (want_r - self._rates) * k
        P = self._pose
        P[:3, 3] += self._vel * dt
        self.path_m += float(np.linalg.norm(self._vel)) * dt
        turn, tilt, roll = np.radians(self._rates * dt)
        hx, hz, *_ = _attitude(P[:3, :3].ravel().tolist())
        if turn:
            Ry = rotation_about_axis((0.0, 1.0, 0.0), float(turn))
            pivot = P[:3, 3] - self.pivot_m * np.array([hx, 0.0, hz])
            P[:3, 3] = pivot + Ry @ (P[:3, 3] - pivot)
            P[:3, :3] = Ry @ P[:3, :3]
        if tilt:
            P[:3, :3] = rotation_about_axis((-hz, 0.0, hx), float(tilt)) @ P[:3, :3]
        if roll:
            P[:3, :3] = rotation_about_axis(P[:3, 2], float(roll)) @ P[:3, :3]

    def _robot(self, instruction, dt: float) -> None:
        """Integrate the velocity set-point (OpenCV camera frame) with a first-order actuator lag."""
        want_v = np.zeros(3)
        want_w = np.zeros(3)
        if instruction is not None and not instruction.get("capture"):
            vel = instruction["velocity"]
            want_v = np.asarray(vel["linear_mps"], dtype=np.float64)
            want_w = np.asarray(vel["angular_dps"], dtype=np.float64)
        k = 1.0 - math.exp(-dt / self.response_s)
        self._vel += (want_v - self._vel) * k
        self._rates += (want_w - self._rates) * k
        P = self._pose
        R_cv = P[:3, :3] * np.array([1.0, -1.0, -1.0])  # world_from_cam_cv rotation: columns x, -y, -z
        P[:3, 3] += R_cv @ self._vel * dt
        self.path_m += float(np.linalg.norm(self._vel)) * dt
        w = np.radians(self._rates) * dt
        R_cv = R_cv @ rotation_about_axis(w, float(np.linalg.norm(w)))
        P[:3, :3] = R_cv * np.array([1.0, -1.0, -1.0])
