"""The instruction policy: from the phone's current pose and a target pose to what a person (or a robot) should do next.

Both poses are the phone's ``world_from_cam`` (OpenGL camera: x right, y up, -z forward; world y up along gravity,
metres), as 4x4 matrices or the 16 column-major numbers WebXR sends.

Directions are what a person means, and do not depend on how the phone is held (portrait or landscape):

- the *heading* is the camera's viewing direction projected on the horizontal plane (near straight up/down it blends
  into the direction of the phone's top edge);
- ``move_left/right`` and ``move_forward/back`` are along the heading's horizontal right and forward axes,
  ``move_up/down`` along gravity;
- ``turn_left/right`` is the change of heading about gravity, ``tilt_up/down`` the change of the viewing direction's
  elevation (about the camera's horizontal x axis), ``roll_left/right`` the rotation about the viewing axis
  (``roll_left`` = counter-clockwise as the user sees the screen). With ``free_roll`` (the default) roll is compared
  modulo 90 degrees, so turning the phone to landscape never asks the user to turn it back.

``instruct`` is stateless; ``Coach`` adds pose smoothing (one-euro filter), hysteresis, hold-still-then-capture,
coarse-to-fine ordering that finishes one movement before starting the next, and serialisable state. The hot path is
plain-float Python (no numpy per call beyond reading the input), so an update costs tens of microseconds.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from guidance.frames import as_matrix4

# action for a positive / negative error on each axis (see module docstring for the axes)
AXES = ("right", "up", "forward", "turn", "tilt", "roll")
_ACTIONS = {
    "right": ("move_right", "move_left"),
    "up": ("move_up", "move_down"),
    "forward": ("move_forward", "move_back"),
    "turn": ("turn_left", "turn_right"),
    "tilt": ("tilt_up", "tilt_down"),
    "roll": ("roll_left", "roll_right"),
}
OPPOSITE = {}
for _pos, _neg in _ACTIONS.values():
    OPPOSITE[_pos], OPPOSITE[_neg] = _neg, _pos
ACTION_AXIS = {a: ax for ax, pair in _ACTIONS.items() for a in pair}
ACTIONS = tuple(a for pair in _ACTIONS.values() for a in pair) + ("hold", "capture")

_WORDS = {
    "move_left": "Move left",
    "move_right": "Move right",
    "move_up": "Move up",
    "move_down": "Move down",
    "move_forward": "Move forward",
    "move_back": "Move back",
    "turn_left": "Turn left",
    "turn_right": "Turn right",
    "tilt_up": "Tilt up",
    "tilt_down": "Tilt down",
    "roll_left": "Roll left",
    "roll_right": "Roll right",
}
_TRANSLATION = ("right", "up", "forward")
_AXIS_ORDER = _TRANSLATION + ("turn", "tilt", "roll")
_DEG = 180.0 / math.pi
_RAD = math.pi / 180.0
_SQRT3 = math.sqrt(3.0)


# ----------------------------------------------------------------------------------------------------------------------
# plain-float pose helpers (the hot path)


def _read_pose(M) -> tuple[tuple[float, float, float], tuple[float, ...]]:
    """Centre (3 floats) and rotation (9 floats, row-major) of a world_from_cam 4x4 or 16 column-major numbers."""
    if isinstance(M, np.ndarray) and M.shape == (4, 4) and M.dtype == np.float64:
        v = M.ravel().tolist()
    else:
        v = as_matrix4(M).ravel().tolist()
    if not math.isfinite(sum(v)):
        raise ValueError("pose contains non-finite numbers; send finite floats")
    return (v[3], v[7], v[11]), (v[0], v[1], v[2], v[4], v[5], v[6], v[8], v[9], v[10])


def _quat_from_rot(r) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) of a row-major 3x3 rotation (Shepperd's method)."""
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = r
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        q = (0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s)
    elif m00 > m11 and m00 > m22:
        s = math.sqrt(1.0 + m00 - m11 - m22) * 2.0
        q = ((m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s)
    elif m11 > m22:
        s = math.sqrt(1.0 + m11 - m00 - m22) * 2.0
        q = ((m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s)
    else:
        s = math.sqrt(1.0 + m22 - m00 - m11) * 2.0
        q = ((m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s)
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def _rot_from_quat(q) -> tuple[float, ...]:
    w, x, y, z = q
    return (
        1 - 2 * (y * y + z * z),
        2 * (x * y - w * z),
        2 * (x * z + w * y),
        2 * (x * y + w * z),
        1 - 2 * (x * x + z * z),
        2 * (y * z - w * x),
        2 * (x * z - w * y),
        2 * (y * z + w * x),
        1 - 2 * (x * x + y * y),
    )


def _qmul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def _attitude(r):
    """Heading (hx, hz unit horizontal forward), yaw, pitch, roll (radians) of a GL world_from_cam rotation."""
    fx, fy, fz = -r[2], -r[5], -r[8]
    if fy > 1.0:
        fy = 1.0
    elif fy < -1.0:
        fy = -1.0
    n = math.hypot(fx, fz)
    if n >= 0.35:
        hx, hz = fx / n, fz / n
    else:
        # near straight up/down the viewing direction has no heading; the phone's top edge (camera +y) points
        # forward when looking down and backward when looking up. Blend smoothly into it.
        s = -1.0 if fy > 0 else 1.0
        gx, gz = s * r[1], s * r[7]
        gn = math.hypot(gx, gz) or 1.0
        u = max(0.0, (n - 0.15) / 0.2)
        w = u * u * (3.0 - 2.0 * u)
        ax = (fx / n if n > 1e-12 else 0.0) * w + gx / gn * (1.0 - w)
        az = (fz / n if n > 1e-12 else 0.0) * w + gz / gn * (1.0 - w)
        an = math.hypot(ax, az) or 1.0
        hx, hz = ax / an, az / an
    yaw = math.atan2(-hx, -hz)
    pitch = math.asin(fy)
    # reference right (horizontal) and up (in the vertical plane of the view) for roll
    rx, rz = -hz, hx
    ux, uy, uz = -hx * fy, hx * fx + hz * fz, -hz * fy
    xx, xy, xz = r[0], r[3], r[6]
    roll = math.atan2(xx * ux + xy * uy + xz * uz, xx * rx + xz * rz)
    return hx, hz, yaw, pitch, roll


def _wrap(a: float) -> float:
    """Angle wrapped to (-pi, pi]."""
    a = math.fmod(a + math.pi, 2.0 * math.pi)
    if a < 0:
        a += 2.0 * math.pi
    return a - math.pi


@dataclass
class PoseError:
    """Errors of the current pose with respect to the target, in the person's frame (see module docstring)."""

    right_m: float
    up_m: float
    forward_m: float
    turn_deg: float
    tilt_deg: float
    roll_deg: float
    position_error_m: float
    angle_error_deg: float
    linear_cam: tuple  # displacement to the target in the current OpenCV camera frame (m)
    angular_cam: tuple  # rotation vector to the (roll-snapped) target in the current OpenCV camera frame (deg)
    heading: tuple = (0.0, -1.0)  # current horizontal forward (x, z)
    attitude: tuple = (0.0, 0.0, 0.0)  # current yaw, pitch, roll (radians)

    def axis(self, name: str) -> float:
        return {
            "right": self.right_m,
            "up": self.up_m,
            "forward": self.forward_m,
            "turn": self.turn_deg,
            "tilt": self.tilt_deg,
            "roll": self.roll_deg,
        }[name]


def _pose_error(cp, cq, cr, tp, tq, tr, free_roll: bool, target_attitude=None) -> PoseError:
    hx, hz, yaw_c, pitch_c, roll_c = _attitude(cr)
    _, _, yaw_t, pitch_t, roll_t = target_attitude or _attitude(tr)
    dx, dy, dz = tp[0] - cp[0], tp[1] - cp[1], tp[2] - cp[2]
    right = -hz * dx + hx * dz
    forward = hx * dx + hz * dz
    turn = _wrap(yaw_t - yaw_c) * _DEG
    tilt = (pitch_t - pitch_c) * _DEG
    roll = _wrap(roll_t - roll_c) * _DEG
    if free_roll:
        k = round(roll / 90.0)
        if k:
            roll -= 90.0 * k
            a = -k * 45.0 * _RAD  # half of -k*90 degrees, about the camera's z axis
            tq = _qmul(tq, (math.cos(a), 0.0, 0.0, math.sin(a)))
    # relative rotation current -> target in the current camera frame (GL), then to OpenCV (y, z flipped)
    cw, cx, cy, cz = cq
    rel = _qmul((cw, -cx, -cy, -cz), tq)
    if rel[0] < 0:
        rel = (-rel[0], -rel[1], -rel[2], -rel[3])
    vn = math.sqrt(rel[1] * rel[1] + rel[2] * rel[2] + rel[3] * rel[3])
    angle = 2.0 * math.atan2(vn, rel[0])
    if vn > 1e-12:
        scale = angle * _DEG / vn
        angular = (rel[1] * scale, -rel[2] * scale, -rel[3] * scale)
    else:
        angular = (0.0, 0.0, 0.0)
    linear = (
        cr[0] * dx + cr[3] * dy + cr[6] * dz,
        -(cr[1] * dx + cr[4] * dy + cr[7] * dz),
        -(cr[2] * dx + cr[5] * dy + cr[8] * dz),
    )
    return PoseError(
        right,
        dy,
        forward,
        turn,
        tilt,
        roll,
        math.sqrt(dx * dx + dy * dy + dz * dz),
        angle * _DEG,
        linear,
        angular,
        (hx, hz),
        (yaw_c, pitch_c, roll_c),
    )


def pose_error(current, target, free_roll: bool = True) -> PoseError:
    """Errors of ``current`` with respect to ``target`` (both phone world_from_cam) in the person's frame."""
    cp, cr = _read_pose(current)
    tp, tr = _read_pose(target)
    return _pose_error(cp, _quat_from_rot(cr), cr, tp, _quat_from_rot(tr), tr, free_roll)


# ----------------------------------------------------------------------------------------------------------------------
# instructions


def _step(axis: str, value: float) -> dict:
    action = _ACTIONS[axis][0 if value > 0 else 1]
    if axis in ("right", "up", "forward"):
        return {"action": action, "amount": max(1, int(round(abs(value) * 100.0))), "unit": "cm"}
    return {"action": action, "amount": max(1, int(round(abs(value)))), "unit": "deg"}


def step_text(step: dict) -> str:
    """One short sentence for a step: "Move left 32 cm", "Turn right 4°", "Hold still", "Capture"."""
    a = step["action"]
    if a == "hold":
        return "Hold still"
    if a == "capture":
        return "Capture"
    unit = "cm" if step["unit"] == "cm" else "°"
    sep = " " if unit == "cm" else ""
    return f"{_WORDS[a]} {step['amount']}{sep}{unit}"


def velocity_setpoint(
    err: PoseError,
    gain_linear: float = 1.0,
    max_linear_mps: float = 0.5,
    gain_angular: float = 1.0,
    max_angular_dps: float = 45.0,
) -> dict:
    """Proportional, saturated velocity towards the target in the current OpenCV camera frame (x right, y down,
    z forward): ``linear_mps`` in m/s, ``angular_dps`` a rotation-rate vector in deg/s."""
    lx, ly, lz = (gain_linear * v for v in err.linear_cam)
    n = math.sqrt(lx * lx + ly * ly + lz * lz)
    if n > max_linear_mps:
        s = max_linear_mps / n
        lx, ly, lz = lx * s, ly * s, lz * s
    wx, wy, wz = (gain_angular * v for v in err.angular_cam)
    n = math.sqrt(wx * wx + wy * wy + wz * wz)
    if n > max_angular_dps:
        s = max_angular_dps / n
        wx, wy, wz = wx * s, wy * s, wz * s
    return {
        "linear_mps": [round(lx, 4) + 0.0, round(ly, 4) + 0.0, round(lz, 4) + 0.0],
        "angular_dps": [round(wx, 3) + 0.0, round(wy, 3) + 0.0, round(wz, 3) + 0.0],
        "frame": "camera",
    }


def _ordered_axes(err: PoseError, thr_m: float, thr_deg: float, coarse_m: float) -> list[str]:
    """Axes needing correction, coarse-to-fine: large translations, then rotations, then fine translations,
    each group by decreasing size."""
    return _ordered_axes_values({ax: err.axis(ax) for ax in AXES}, thr_m, thr_deg, coarse_m)


def _ordered_axes_values(ev: dict, thr_m: float, thr_deg: float, coarse_m: float) -> list[str]:
    coarse, rot, fine = [], [], []
    for ax in _TRANSLATION:
        v = ev[ax]
        a = abs(v)
        if a > coarse_m:
            coarse.append((a, ax))
        elif a > thr_m:
            fine.append((a, ax))
    for ax in ("turn", "tilt", "roll"):
        v = ev[ax]
        if abs(v) > thr_deg:
            rot.append((abs(v), ax))
    out: list[str] = []
    for group in (coarse, rot, fine):
        # by size, compared at 1 mm / 0.001 deg so float noise cannot swap two equal errors; ties in a fixed axis order
        group.sort(key=lambda item: (-round(item[0], 3), _AXIS_ORDER.index(item[1])))
        out.extend(ax for _, ax in group)
    return out


def _largest_missing(err: PoseError, tol_m: float, tol_deg: float) -> str:
    """When no single axis passes its threshold but the pose is still off (or steady, yet outside the capture
    margin), the biggest axis of whichever error is the larger fraction of its tolerance: asking for a turn
    when the position is what is missing would leave the person stuck."""
    if err.position_error_m / tol_m >= err.angle_error_deg / tol_deg:
        return max(("right", "up", "forward"), key=lambda a: abs(err.axis(a)))
    return max(("turn", "tilt", "roll"), key=lambda a: abs(err.axis(a)))


def _instruction(err: PoseError, aligned: bool, capture: bool, steps: list[dict], velocity: dict) -> dict:
    return {
        "aligned": aligned,
        "capture": capture,
        "position_error_m": round(err.position_error_m, 4),
        "angle_error_deg": round(err.angle_error_deg, 2),
        "steps": steps,
        "text": step_text(steps[0]) if steps else "",
        "velocity": velocity,
    }


def instruct(
    current,
    target,
    tolerance_m: float = 0.05,
    tolerance_deg: float = 3.0,
    *,
    free_roll: bool = True,
    coarse_m: float = 0.15,
) -> dict:
    """The Instruction (DESIGN.md) that takes the phone at ``current`` to ``target`` (both phone world_from_cam).

    Stateless: within tolerance it answers ``capture``; otherwise every axis off by more than its share of the
    tolerance (tolerance / sqrt(3)), coarse-to-fine.
    """
    err = pose_error(current, target, free_roll=free_roll)
    vel = velocity_setpoint(err)
    if err.position_error_m <= tolerance_m and err.angle_error_deg <= tolerance_deg:
        return _instruction(err, True, True, [{"action": "capture", "amount": 0, "unit": ""}], vel)
    axes = _ordered_axes(err, tolerance_m / _SQRT3, tolerance_deg / _SQRT3, coarse_m)
    if not axes:
        axes = [_largest_missing(err, tolerance_m, tolerance_deg)]
    return _instruction(err, False, False, [_step(ax, err.axis(ax)) for ax in axes], vel)


# ----------------------------------------------------------------------------------------------------------------------
# the stateful coach


def _toward(error: float, expected_motion: float) -> float:
    """What is left of ``error`` after ``expected_motion``, clamped at zero (no sign change)."""
    left = error - expected_motion
    return left if left * error > 0 else 0.0


def _alpha(cutoff: float, dt: float) -> float:
    tau = 1.0 / (2.0 * math.pi * cutoff)
    return 1.0 / (1.0 + tau / dt)


@dataclass
class _CoachState:
    """Everything a Coach remembers between updates (plain JSON types, so the server can keep it per session)."""

    t: float | None = None
    pos: list = field(default_factory=list)  # filtered centre
    quat: list = field(default_factory=list)  # filtered orientation (w, x, y, z)
    dpos: list = field(default_factory=lambda: [0.0, 0.0, 0.0])  # filtered velocity (m/s)
    dquat: list = field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0])
    target: list = field(default_factory=list)  # 12 numbers of the last target, to notice a new one
    aligned: bool = False
    steady_since: float | None = None
    anchor_pos: list = field(default_factory=list)
    anchor_quat: list = field(default_factory=list)
    primary: str | None = None  # the axis being worked on
    done: list = field(default_factory=list)  # axes corrected once for this target (stricter to reopen)
    prev_pos: list = field(default_factory=list)  # previous smoothed centre and attitude, for the speed estimate
    prev_att: list = field(default_factory=list)
    vel: list = field(default_factory=lambda: [0.0, 0.0, 0.0])  # smoothed world velocity (m/s)
    rates: list = field(default_factory=lambda: [0.0, 0.0, 0.0])  # smoothed yaw, pitch, roll rates (deg/s)
    lead: float | None = None  # anticipation (s), learnt from this person's reactions; kept across targets
    pending: list | None = None  # [axis, time, speed] of a movement just stopped being asked for


class Coach:
    """Stateful guidance for a person: smoothing, hysteresis, hold-still-then-capture, one movement at a time.

    ``update(current, target, t_seconds)`` returns the DESIGN.md Instruction.

    - The pose is smoothed with a one-euro filter (position and orientation quaternion).
    - Aligned when the smoothed pose is within the tolerance; aligned until the error exceeds ``hysteresis`` x
      tolerance, so jitter near the edge does not flicker. While aligned the step is ``hold`` (amount = seconds left);
      after ``hold_seconds`` without moving more than ``steady_fraction`` of the tolerance it is ``capture``
      (``"capture": true``) provided the error is within ``capture_fraction`` x tolerance (a margin for tracking
      drift); held still but only inside the hysteresis band, it goes back to instructing.
    - Steps are coarse-to-fine (translations over ``coarse_m``, then rotations, then fine translations) and the
      movement in progress is finished (to ``finish_fraction`` of its share of the tolerance) before another starts;
      an axis once corrected is reopened only beyond the hysteresis band.
    - Amounts are what will be left a lead time from now at the current speed (people react late), never past
      zero: a predicted overshoot reads as "there", not as the opposite direction. The lead starts at
      ``lead_seconds`` and learns this person's reaction (time for a movement to halve its speed once it is no
      longer asked for), within ``[min_lead_seconds, max_lead_seconds]``.
    - A new target (different matrix) starts over, keeping the smoothing.
    """

    # the configuration, set from __init__'s arguments (and kept in ``self.config`` for to_state)
    tolerance_m: float
    tolerance_deg: float
    hold_seconds: float
    hysteresis: float
    coarse_m: float
    free_roll: bool
    min_cutoff_hz: float
    beta_position: float
    beta_rotation: float
    derivative_cutoff_hz: float
    steady_fraction: float
    finish_fraction: float
    lead_seconds: float
    velocity_cutoff_hz: float
    axis_share: float
    capture_fraction: float
    speed_noise_mps: float
    rate_noise_dps: float
    min_lead_seconds: float
    max_lead_seconds: float
    lead_learning: float
    gain_linear: float
    max_linear_mps: float
    gain_angular: float
    max_angular_dps: float

    def __init__(
        self,
        tolerance_m: float = 0.05,
        tolerance_deg: float = 3.0,
        hold_seconds: float = 0.5,
        *,
        hysteresis: float = 1.5,
        coarse_m: float = 0.15,
        free_roll: bool = True,
        min_cutoff_hz: float = 1.0,
        beta_position: float = 4.0,
        beta_rotation: float = 4.0,
        derivative_cutoff_hz: float = 1.0,
        steady_fraction: float = 0.25,
        finish_fraction: float = 0.5,
        lead_seconds: float = 0.5,
        velocity_cutoff_hz: float = 2.0,
        axis_share: float = 1.0 / _SQRT3,
        capture_fraction: float = 0.85,
        speed_noise_mps: float = 0.02,
        rate_noise_dps: float = 0.7,
        min_lead_seconds: float = 0.3,
        max_lead_seconds: float = 1.2,
        lead_learning: float = 0.5,
        gain_linear: float = 1.0,
        max_linear_mps: float = 0.5,
        gain_angular: float = 1.0,
        max_angular_dps: float = 45.0,
    ):
        if tolerance_m <= 0 or tolerance_deg <= 0 or hold_seconds < 0 or hysteresis < 1.0:
            raise ValueError("tolerances must be positive, hold_seconds >= 0 and hysteresis >= 1")
        self.config = dict(
            tolerance_m=float(tolerance_m),
            tolerance_deg=float(tolerance_deg),
            hold_seconds=float(hold_seconds),
            hysteresis=float(hysteresis),
            coarse_m=float(coarse_m),
            free_roll=bool(free_roll),
            min_cutoff_hz=float(min_cutoff_hz),
            beta_position=float(beta_position),
            beta_rotation=float(beta_rotation),
            derivative_cutoff_hz=float(derivative_cutoff_hz),
            steady_fraction=float(steady_fraction),
            finish_fraction=float(finish_fraction),
            lead_seconds=float(lead_seconds),
            velocity_cutoff_hz=float(velocity_cutoff_hz),
            axis_share=float(axis_share),
            capture_fraction=float(capture_fraction),
            speed_noise_mps=float(speed_noise_mps),
            rate_noise_dps=float(rate_noise_dps),
            min_lead_seconds=float(min_lead_seconds),
            max_lead_seconds=float(max_lead_seconds),
            lead_learning=float(lead_learning),
            gain_linear=float(gain_linear),
            max_linear_mps=float(max_linear_mps),
            gain_angular=float(gain_angular),
            max_angular_dps=float(max_angular_dps),
        )
        for k, v in self.config.items():
            setattr(self, k, v)
        self._s = _CoachState()
        # parsed target, recomputed when the target changes (not part of the state)
        self._target_cache: tuple | None = None
        self._speeds = {ax: 0.0 for ax in AXES}  # this update's speed along each axis (scratch)

    # -- state ---------------------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the pose history and the progress towards the target."""
        self._s = _CoachState()

    def to_state(self) -> dict:
        """JSON-serialisable state (configuration and memory)."""
        return {"format": "vantage.coach/1", "config": dict(self.config), "state": asdict(self._s)}

    @classmethod
    def from_state(cls, doc: dict) -> "Coach":
        """A Coach that continues exactly where ``to_state`` left off."""
        if not isinstance(doc, dict) or doc.get("format") != "vantage.coach/1":
            raise ValueError("not a vantage.coach/1 state; pass what Coach.to_state() returned")
        coach = cls(**doc["config"])
        known = _CoachState.__dataclass_fields__
        coach._s = _CoachState(**{k: v for k, v in doc["state"].items() if k in known})
        return coach

    @property
    def aligned(self) -> bool:
        return self._s.aligned

    # -- smoothing -----------------------------------------------------------------------------------------------------
    def _filter(self, p, q, t: float):
        s = self._s
        if s.t is None or not s.pos or t <= s.t - 1.0:
            s.t, s.pos, s.quat = t, list(p), list(q)
            s.dpos, s.dquat = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]
            return p, q
        dt = t - s.t
        if dt < 1e-4:
            dt = 1e-4
        s.t = max(t, s.t)
        ad = _alpha(self.derivative_cutoff_hz, dt)
        # position: derivative, speed-dependent cutoff, then the low-pass (unrolled: this is the hot path)
        px, py, pz = s.pos
        vx, vy, vz = s.dpos
        vx += ad * ((p[0] - px) / dt - vx)
        vy += ad * ((p[1] - py) / dt - vy)
        vz += ad * ((p[2] - pz) / dt - vz)
        a = _alpha(self.min_cutoff_hz + self.beta_position * math.sqrt(vx * vx + vy * vy + vz * vz), dt)
        fp = (px + a * (p[0] - px), py + a * (p[1] - py), pz + a * (p[2] - pz))
        # orientation: quaternion components, kept in the previous one's hemisphere, renormalised
        qw, qx, qy, qz = s.quat
        w, x, y, z = q
        if w * qw + x * qx + y * qy + z * qz < 0:
            w, x, y, z = -w, -x, -y, -z
        dw, dx, dy, dz = s.dquat
        dw += ad * ((w - qw) / dt - dw)
        dx += ad * ((x - qx) / dt - dx)
        dy += ad * ((y - qy) / dt - dy)
        dz += ad * ((z - qz) / dt - dz)
        a = _alpha(self.min_cutoff_hz + self.beta_rotation * math.sqrt(dw * dw + dx * dx + dy * dy + dz * dz), dt)
        w, x, y, z = qw + a * (w - qw), qx + a * (x - qx), qy + a * (y - qy), qz + a * (z - qz)
        n = math.sqrt(w * w + x * x + y * y + z * z)
        fq = (w / n, x / n, y / n, z / n)
        s.pos, s.quat, s.dpos, s.dquat = list(fp), list(fq), [vx, vy, vz], [dw, dx, dy, dz]
        return fp, fq

    # -- policy --------------------------------------------------------------------------------------------------------
    def _predict(self, err: PoseError, fp, t: float, dt: float) -> dict:
        """Axis errors expected ``lead_seconds`` from now at the current (smoothed) speed: a person reacts late, so
        showing what will be left when they react stops them on the target instead of past it."""
        s = self._s
        att = [err.attitude[0], err.attitude[1], err.attitude[2]]
        if s.prev_pos and dt > 0:
            a = _alpha(self.velocity_cutoff_hz, dt)
            for i in range(3):
                s.vel[i] += a * ((fp[i] - s.prev_pos[i]) / dt - s.vel[i])
                s.rates[i] += a * (_wrap(att[i] - s.prev_att[i]) * _DEG / dt - s.rates[i])
        s.prev_pos, s.prev_att = list(fp), att
        hx, hz = err.heading
        v, r = s.vel, s.rates
        sp = {
            "right": -hz * v[0] + hx * v[2],
            "up": v[1],
            "forward": hx * v[0] + hz * v[2],
            "turn": r[0],
            "tilt": r[1],
            "roll": r[2],
        }
        if s.lead is None:
            s.lead = self.lead_seconds
        # learn this person's reaction: after the primary movement changed, the time until its speed halved
        if s.pending is not None:
            ax, t0, v0 = s.pending
            if sp[ax] * (1.0 if v0 > 0 else -1.0) <= 0.5 * abs(v0):
                s.lead += self.lead_learning * (min(self.max_lead_seconds, max(self.min_lead_seconds, t - t0)) - s.lead)
                s.pending = None
            elif t - t0 > 2.0:
                s.pending = None
        # soft dead-band: below the noise floor of the speed estimate there is no motion to anticipate
        speed = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
        lead = s.lead * max(0.0, speed - self.speed_noise_mps) / speed if speed > 0 else 0.0
        rate = math.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
        lead_r = s.lead * max(0.0, rate - self.rate_noise_dps) / rate if rate > 0 else 0.0
        self._speeds = sp
        # the prediction only shortens what is left: a predicted overshoot reads as "there" (0), never as the
        # opposite direction while the person is still on the way
        return {
            "right": _toward(err.right_m, lead * sp["right"]),
            "up": _toward(err.up_m, lead * sp["up"]),
            "forward": _toward(err.forward_m, lead * sp["forward"]),
            "turn": _toward(err.turn_deg, lead_r * r[0]),
            "tilt": _toward(err.tilt_deg, lead_r * r[1]),
            "roll": _toward(err.roll_deg, lead_r * r[2]),
        }

    def _primary_changed(self, old: str | None, t: float) -> None:
        """Start timing the person's reaction when the movement they were making is no longer asked for."""
        s = self._s
        if old is None or s.primary == old:
            return
        v0 = self._speeds[old]
        if abs(v0) > (3.0 * self.speed_noise_mps if old in _TRANSLATION else 3.0 * self.rate_noise_dps):
            s.pending = [old, t, v0]

    def update(self, current_world_from_cam, target, t_seconds: float) -> dict:
        """The Instruction for the phone at ``current_world_from_cam`` (4x4 or 16 column-major) heading for
        ``target`` at time ``t_seconds`` (any monotonic clock)."""
        s = self._s
        t = float(t_seconds)
        cp, cr = _read_pose(current_world_from_cam)
        if isinstance(target, np.ndarray) and target.shape == (4, 4):
            key = target.ravel().tolist()[:12]
        else:
            key = as_matrix4(target).ravel().tolist()[:12]
        cache = self._target_cache
        if cache is None or cache[0] != key:
            tp, tr = _read_pose(target)
            cache = self._target_cache = (key, tp, tr, _quat_from_rot(tr), _attitude(tr))
        if key != s.target:
            s.target = key
            s.aligned, s.steady_since, s.primary, s.done = False, None, None, []
        _, tp, tr, tq, tatt = cache
        dt = t - s.t if s.t is not None else 0.0
        fp, fq = self._filter(cp, _quat_from_rot(cr), t)
        err = _pose_error(fp, fq, _rot_from_quat(fq), tp, tq, tr, self.free_roll, tatt)
        ev = self._predict(err, fp, t, dt)
        old_primary = s.primary
        vel = velocity_setpoint(err, self.gain_linear, self.max_linear_mps, self.gain_angular, self.max_angular_dps)
        tol_m, tol_deg, h = self.tolerance_m, self.tolerance_deg, self.hysteresis
        thr_m, thr_deg = tol_m * self.axis_share, tol_deg * self.axis_share
        pe, ae = err.position_error_m, err.angle_error_deg
        # the movement in progress ends once its axis is (about to be) well inside its share of the tolerance
        if s.primary is not None:
            lim = (thr_m if s.primary in _TRANSLATION else thr_deg) * self.finish_fraction
            if abs(ev[s.primary]) <= lim:
                if s.primary not in s.done:
                    s.done.append(s.primary)
                s.primary = None
        if s.aligned:
            s.aligned = pe <= h * tol_m and ae <= h * tol_deg
        else:
            s.aligned = pe <= tol_m and ae <= tol_deg and s.primary is None
        if s.aligned:
            s.primary = None
            self._primary_changed(old_primary, t)
            cf = self.capture_fraction
            out = self._hold(err, fp, fq, t, vel, pe <= cf * tol_m and ae <= cf * tol_deg)
            if out is not None:
                return out
            s.aligned = False  # held still, but outside the tolerance: it is a real error, not jitter
        s.steady_since = None
        axes = _ordered_axes_values(ev, thr_m, thr_deg, self.coarse_m)
        # an axis corrected once is reopened only beyond the hysteresis band (no flip-flopping around zero)
        if s.done:
            axes = [
                ax for ax in axes if ax not in s.done or abs(ev[ax]) > h * (thr_m if ax in _TRANSLATION else thr_deg)
            ]
        # finish the movement in progress before starting another
        if s.primary is not None:
            if s.primary in axes:
                axes.remove(s.primary)
            axes.insert(0, s.primary)
        if not axes:
            axes = [_largest_missing(err, tol_m, tol_deg)]
        if s.primary != axes[0]:
            s.primary = axes[0]
            if s.primary in s.done:
                s.done.remove(s.primary)
        self._primary_changed(old_primary, t)
        return _instruction(err, False, False, [_step(ax, ev[ax] or err.axis(ax)) for ax in axes], vel)

    def _hold(self, err: PoseError, fp, fq, t: float, vel: dict, within: bool) -> dict | None:
        """``hold`` while the pose settles; ``capture`` once it has been steady for ``hold_seconds`` within the
        tolerance; None when it has been steady that long but only within the hysteresis band."""
        s = self._s
        r_m = self.steady_fraction * self.tolerance_m
        r_deg = self.steady_fraction * self.tolerance_deg
        moved = True
        if s.steady_since is not None and s.anchor_pos:
            ap, aq = s.anchor_pos, s.anchor_quat
            dist = math.sqrt(sum((fp[i] - ap[i]) ** 2 for i in range(3)))
            dot = min(1.0, abs(sum(fq[i] * aq[i] for i in range(4))))
            moved = dist > r_m or 2.0 * math.acos(dot) * _DEG > r_deg
        if moved:
            s.steady_since, s.anchor_pos, s.anchor_quat = t, list(fp), list(fq)
        assert s.steady_since is not None  # set just above when it was not
        held = t - s.steady_since
        if held >= self.hold_seconds:
            if not within:
                s.steady_since = None
                return None
            return _instruction(err, True, True, [{"action": "capture", "amount": 0, "unit": ""}], vel)
        left = round(max(0.0, self.hold_seconds - held), 1)
        return _instruction(err, True, False, [{"action": "hold", "amount": left, "unit": "s"}], vel)
