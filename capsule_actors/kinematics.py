"""Forward and inverse kinematics of the 4-DOF RCM arm on its XYZ stage.

The arm (paper, Sec. III-A) is a chain ``base_from_tool = H1 H2 H3 H4`` with
standard four-parameter Denavit-Hartenberg links for joints 1-3,
``Hj = Tz(dj) Rz(thetaj) Tx(aj) Rx(alphaj)``, and a six-parameter link for
joint 4, ``H4 = Tz(d4) Rz(theta4) Ty(b4) Ry(beta4) Tx(a4) Rx(alpha4)``
(Zhuang's complete and parametrically continuous model), so small
manufacturing errors in every link can be represented and calibrated.

Frames
------
* base ``{b}``: origin at the remote centre of motion (RCM) when the XYZ
  stage is at zero; ``z`` up, ``x`` horizontal towards the eye. The stage
  translates the whole chain: ``base_from_tool = T(stage) @ chain``.
* tool ``{t}``: origin at the metal tooltip, ``z`` along the tool shaft
  (pointing out of the tip, into the eye). The fibre sits on this axis at
  ``fiber_offset_m`` (see :mod:`capsule_actors.drivers.sim.scenario`).

Joints ``q = (theta1_rad, theta2_rad, d3_m, theta4_rad)``: with the nominal
parameters ``theta1`` pitches the shaft (negative = tip down), ``theta2``
yaws it, ``d3`` inserts it through the RCM and ``theta4`` rolls it. The shaft
direction is ``(cos t1 cos t2, sin t2, sin t1 cos t2)`` and the tooltip sits
``d3 + d3_offset`` from the RCM along it. The chain is singular only at
``|theta2| = 90 deg``, far outside the joint limits.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares

N_JOINTS = 4
# DH table columns for joints 1-3: d_m, theta_offset_rad, a_m, alpha_rad.
# Joint 4 row: d_m, theta_offset_rad, b_m, beta_rad, a_m, alpha_rad.
_HALF_PI = np.pi / 2.0


@dataclass(frozen=True)
class KinematicParams:
    """Kinematic parameters of the arm.

    ``dh_m_rad`` is a (3, 4) table for joints 1-3 (d_m, theta_offset_rad, a_m,
    alpha_rad); ``link4`` is (6,) (d_m, theta_offset_rad, b_m, beta_rad, a_m,
    alpha_rad); ``base_rotation`` is the fixed rotation from the base frame to
    joint 1's frame (a 3x3 matrix).
    """

    dh_m_rad: NDArray[np.float64]
    link4: NDArray[np.float64]
    base_rotation: NDArray[np.float64] = field(
        default_factory=lambda: _rot_x(_HALF_PI)
    )

    def __post_init__(self) -> None:
        dh = np.asarray(self.dh_m_rad, dtype=np.float64)
        l4 = np.asarray(self.link4, dtype=np.float64)
        rb = np.asarray(self.base_rotation, dtype=np.float64)
        if dh.shape != (3, 4) or not np.all(np.isfinite(dh)):
            raise ValueError(f"dh_m_rad: expected finite (3, 4), got {dh.shape}")
        if l4.shape != (6,) or not np.all(np.isfinite(l4)):
            raise ValueError(f"link4: expected finite (6,), got {l4.shape}")
        if rb.shape != (3, 3) or not np.allclose(rb @ rb.T, np.eye(3), atol=1e-9):
            raise ValueError("base_rotation: expected a 3x3 rotation matrix")
        object.__setattr__(self, "dh_m_rad", dh)
        object.__setattr__(self, "link4", l4)
        object.__setattr__(self, "base_rotation", rb)

    @classmethod
    def nominal(cls) -> KinematicParams:
        """The design values the software knows."""
        dh = np.array(
            [
                [0.0, 0.0, 0.0, -_HALF_PI],  # joint 1: pitch about base -y
                [0.0, _HALF_PI, 0.0, _HALF_PI],  # joint 2: yaw; offset puts shaft on +x
                [0.0, 0.0, 0.0, 0.0],  # joint 3: prismatic along the shaft
            ]
        )
        return cls(dh_m_rad=dh, link4=np.zeros(6))

    def as_vector(self) -> NDArray[np.float64]:
        """All 18 link parameters, for calibration."""
        return np.concatenate([self.dh_m_rad.ravel(), self.link4])

    def with_vector(self, vector: ArrayLike) -> KinematicParams:
        v = np.asarray(vector, dtype=np.float64)
        if v.shape != (18,):
            raise ValueError(f"vector: expected (18,), got {v.shape}")
        return replace(self, dh_m_rad=v[:12].reshape(3, 4), link4=v[12:].copy())

    def perturbed(
        self, rng: np.random.Generator, length_sigma_m: float, angle_sigma_rad: float
    ) -> KinematicParams:
        """A 'true' robot: every link parameter off by a Gaussian error."""
        if length_sigma_m < 0 or angle_sigma_rad < 0:
            raise ValueError("sigmas must be >= 0")
        sig = np.array([length_sigma_m, angle_sigma_rad, length_sigma_m, angle_sigma_rad] * 3
                       + [length_sigma_m, angle_sigma_rad, length_sigma_m, angle_sigma_rad,
                          length_sigma_m, angle_sigma_rad])
        return self.with_vector(self.as_vector() + rng.normal(0.0, 1.0, 18) * sig)


@dataclass(frozen=True)
class JointLimits:
    """Position and speed limits per joint, in SI (rad, m, rad/s, m/s)."""

    lower: NDArray[np.float64] = field(
        default_factory=lambda: np.array([np.deg2rad(-85.0), np.deg2rad(-45.0), 0.0, -np.pi])
    )
    upper: NDArray[np.float64] = field(
        default_factory=lambda: np.array([np.deg2rad(0.0), np.deg2rad(45.0), 0.025, np.pi])
    )
    velocity: NDArray[np.float64] = field(
        default_factory=lambda: np.array([np.deg2rad(30.0), np.deg2rad(30.0), 0.005,
                                          np.deg2rad(90.0)])
    )

    def __post_init__(self) -> None:
        for name in ("lower", "upper", "velocity"):
            v = np.asarray(getattr(self, name), dtype=np.float64)
            if v.shape != (N_JOINTS,) or not np.all(np.isfinite(v)):
                raise ValueError(f"{name}: expected finite (4,), got {v.shape}")
            object.__setattr__(self, name, v)
        if not np.all(self.lower < self.upper):
            raise ValueError("lower must be < upper for every joint")
        if not np.all(self.velocity > 0):
            raise ValueError("velocity limits must be > 0")

    def contains(self, q: ArrayLike) -> NDArray[np.bool_]:
        """True where every joint of each row of ``q`` (..., 4) is within limits."""
        qa = np.asarray(q, dtype=np.float64)
        return np.all((qa >= self.lower) & (qa <= self.upper), axis=-1)

    def clip(self, q: ArrayLike) -> NDArray[np.float64]:
        return np.clip(np.asarray(q, dtype=np.float64), self.lower, self.upper)


def _rot_x(a: float) -> NDArray[np.float64]:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _batch_rz(a: NDArray[np.float64]) -> NDArray[np.float64]:
    out = np.zeros(a.shape + (4, 4))
    c, s = np.cos(a), np.sin(a)
    out[..., 0, 0] = c
    out[..., 0, 1] = -s
    out[..., 1, 0] = s
    out[..., 1, 1] = c
    out[..., 2, 2] = 1.0
    out[..., 3, 3] = 1.0
    return out


def _rx(a: float) -> NDArray[np.float64]:
    out = np.eye(4)
    out[:3, :3] = _rot_x(a)
    return out


def _ry(a: float) -> NDArray[np.float64]:
    c, s = np.cos(a), np.sin(a)
    out = np.eye(4)
    out[0, 0], out[0, 2], out[2, 0], out[2, 2] = c, s, -s, c
    return out


def _trans(x: float, y: float, z: float) -> NDArray[np.float64]:
    out = np.eye(4)
    out[:3, 3] = (x, y, z)
    return out


def _as_joints(q: ArrayLike) -> NDArray[np.float64]:
    qa = np.asarray(q, dtype=np.float64)
    if qa.shape[-1:] != (N_JOINTS,):
        raise ValueError(f"q: expected shape (..., 4), got {qa.shape}")
    if not np.all(np.isfinite(qa)):
        raise ValueError("q: contains non-finite values")
    return qa


def forward_kinematics(
    q: ArrayLike, params: KinematicParams, stage_m: ArrayLike = (0.0, 0.0, 0.0)
) -> NDArray[np.float64]:
    """Tool pose(s) in the base frame.

    Parameters
    ----------
    q : array_like, shape (..., 4)
        Joints (theta1_rad, theta2_rad, d3_m, theta4_rad).
    params : KinematicParams
    stage_m : array_like, shape (3,)
        XYZ stage position (m) in the base frame.

    Returns
    -------
    ndarray, shape (..., 4, 4)
        ``base_from_tool``: column 3 is the tooltip position (m), column 2
        the tool axis.
    """
    qa = _as_joints(q)
    stage = np.asarray(stage_m, dtype=np.float64)
    if stage.shape != (3,):
        raise ValueError(f"stage_m: expected (3,), got {stage.shape}")
    rotation, link_tails, tail4 = _constant_links(params)
    pre = _trans(*stage) @ rotation
    out = np.broadcast_to(pre, qa.shape[:-1] + (4, 4)).copy()
    dh = params.dh_m_rad
    for j in range(3):
        d, th0, _a, _al = dh[j]
        if j == 2:  # prismatic: the joint variable adds to d
            head = np.zeros(qa.shape[:-1] + (4, 4))
            head[...] = _batch_rz(np.full(qa.shape[:-1], th0))
            head[..., 2, 3] = d + qa[..., 2]
        else:
            head = _batch_rz(qa[..., j] + th0)
            head[..., 2, 3] = d
        out = out @ head @ link_tails[j]
    d4, th40 = params.link4[:2]
    head4 = _batch_rz(qa[..., 3] + th40)
    head4[..., 2, 3] = d4
    return out @ head4 @ tail4


_LINK_CACHE: dict[bytes, tuple[NDArray, tuple[NDArray, ...], NDArray]] = {}
_LINK_CACHE_MAX = 64  # distinct parameter sets (a calibration fit tries many: then rebuilt)


def _constant_links(params: KinematicParams) -> tuple[NDArray, tuple[NDArray, ...], NDArray]:
    """The joint-independent matrices of :func:`forward_kinematics` (read-only copies):
    the base rotation (4x4), each link's tail ``trans(a) rx(alpha)`` and link 4's tail.
    Pure functions of ``params``, cached by value: the same products, so the same bits."""
    key = params.dh_m_rad.tobytes() + params.link4.tobytes() + params.base_rotation.tobytes()
    hit = _LINK_CACHE.get(key)
    if hit is not None:
        return hit
    rotation = np.eye(4)
    rotation[:3, :3] = params.base_rotation
    tails = tuple(_trans(a, 0.0, 0.0) @ _rx(al) for _d, _th0, a, al in params.dh_m_rad)
    _d4, _th40, b4, be4, a4, al4 = params.link4
    tail4 = _trans(0.0, b4, 0.0) @ _ry(be4) @ _trans(a4, 0.0, 0.0) @ _rx(al4)
    for m in (rotation, *tails, tail4):
        m.flags.writeable = False
    if len(_LINK_CACHE) >= _LINK_CACHE_MAX:
        _LINK_CACHE.clear()
    _LINK_CACHE[key] = (rotation, tails, tail4)
    return rotation, tails, tail4


def tool_axis_nominal(theta1_rad: ArrayLike, theta2_rad: ArrayLike) -> NDArray[np.float64]:
    """Shaft direction for the nominal arm (closed form), shape (..., 3)."""
    t1 = np.asarray(theta1_rad, dtype=np.float64)
    t2 = np.asarray(theta2_rad, dtype=np.float64)
    return np.stack([np.cos(t1) * np.cos(t2), np.sin(t2), np.sin(t1) * np.cos(t2)], axis=-1)


@dataclass(frozen=True)
class IKResult:
    q: NDArray[np.float64]
    ok: bool
    position_error_m: float
    reason: str = ""


def inverse_kinematics(
    tip_in_base_m: ArrayLike,
    params: KinematicParams,
    theta4_rad: float = 0.0,
    stage_m: ArrayLike = (0.0, 0.0, 0.0),
    limits: JointLimits | None = None,
    tolerance_m: float = 1e-7,
) -> IKResult:
    """Joints that put the tooltip at ``tip_in_base_m`` with roll ``theta4_rad``.

    The closed-form nominal solution (shaft through the RCM) seeds a
    Levenberg-Marquardt refinement on the given parameters, so the result is
    exact for a calibrated, non-ideal arm too. ``ok`` is False (with a
    ``reason``) when the target is unreachable or outside ``limits``.
    """
    p = np.asarray(tip_in_base_m, dtype=np.float64)
    stage = np.asarray(stage_m, dtype=np.float64)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ValueError(f"tip_in_base_m: expected finite (3,), got {p.shape}")
    rel = p - stage
    dist = float(np.linalg.norm(rel))
    if dist < 1e-9:
        return IKResult(np.array([0.0, 0.0, 0.0, theta4_rad]), False, dist, "target at the RCM")
    u = rel / dist
    q0 = np.array([np.arctan2(u[2], u[0]), np.arcsin(np.clip(u[1], -1, 1)),
                   dist - params.dh_m_rad[2, 0] - params.link4[0], theta4_rad])

    def residual(x: NDArray[np.float64]) -> NDArray[np.float64]:
        q = np.array([x[0], x[1], x[2], theta4_rad])
        return forward_kinematics(q, params, stage)[:3, 3] - p

    sol = least_squares(residual, q0[:3], method="lm", xtol=1e-14, ftol=1e-14)
    q = np.array([sol.x[0], sol.x[1], sol.x[2], theta4_rad])
    err = float(np.linalg.norm(residual(sol.x)))
    if err > tolerance_m:
        return IKResult(q, False, err, f"no solution within {tolerance_m:g} m (err {err:.3g} m)")
    if limits is not None and not bool(limits.contains(q)):
        return IKResult(q, False, err, "outside joint limits")
    return IKResult(q, True, err)
