"""The typed records the avoidance stages exchange (no rclpy): what each topic of the contract carries.

Every runtime passes these between the stages: the in-process pipeline directly, the nodes through
their messages (:mod:`spiral_avoid.nodes.messages` converts each one to and from its message). Times
are the stamps of the instants the values belong to (s, node clock); angles in rad, NED/FRD frames.
"""

from __future__ import annotations

from dataclasses import dataclass

from spiral_avoid.core.supervisor import Mode


@dataclass(frozen=True)
class Attitude:
    """One attitude sample: stamp (s), ZYX Euler angles (rad) and body yaw rate (rad/s, FRD)."""

    t: float
    roll: float
    pitch: float
    yaw: float
    yaw_rate: float


@dataclass(frozen=True)
class Velocity:
    """One velocity sample: stamp (s) and the vertical speed z_dot (m/s, NED: down positive)."""

    t: float
    z_dot: float


@dataclass(frozen=True)
class Reference:
    """The decision's output: stamp = time of k_d (s), reference features s* and heading at k_d (rad)."""

    t: float
    sigma_ref: float
    gamma_ref: float
    psi_kd: float


@dataclass(frozen=True)
class VPCOutput:
    """One VPC step: stamp (s), u* = (thrust N, yaw-rate command rad/s), J_s* (finite), predicted
    headings psi_0..psi_N (rad). ``fallback``: not a command to fly (the controller's bounded fallback,
    or features whose rate filter is not warmed up)."""

    t: float
    thrust: float
    yaw_rate: float
    j_s: float
    headings: tuple[float, ...]
    fallback: bool


@dataclass(frozen=True)
class SupervisorState:
    """One supervisor step, stamped t_k = k T_s: the mode, J_psi* (NaN while undefined), the active
    setpoint (N, rad/s) and its source (``"vpc"`` | ``"regular"``). ``note`` is the core supervisor's
    (why it flew regular control while avoiding, or why it stopped); ``why`` says why the stage gave it
    no VPC output while avoiding ('' when it did); ``switched`` marks the step the mode changed."""

    t: float
    k: int
    mode: Mode
    j_psi: float
    thrust_n: float
    yaw_rate_cmd_radps: float
    source: str
    note: str = ""
    switched: bool = False
    why: str = ""

    @property
    def regular_while_avoiding(self) -> str | None:
        """Why this step flies regular control in ``avoiding`` mode (None when it does not)."""
        if self.mode is Mode.AVOIDING and self.source != "vpc":
            return self.why or self.note or "regular control"
        return None
