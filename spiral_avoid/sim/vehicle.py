"""The simulated vehicle behind the SITL autopilot, and the simulator's clock pacing (no rclpy).

:class:`SimVehicle` is the plant as the MAVLink server's vehicle
(:class:`~spiral_avoid.mavlink.sitl.VehicleLike`): it flies the offboard setpoint (thrust, yaw rate
and the setpoint's roll and pitch) or, when the autopilot flies, the vehicle's own controller.
:func:`clock_due_after_data` is when the ``quadrotor_sim`` node publishes an instant's ``/clock``.
The node wraps both; a test or another runtime can drive them without ROS.
"""

from __future__ import annotations

import math

from spiral_avoid.core.supervisor import RegularController, SupervisorConfig
from spiral_avoid.sim.plant import QuadrotorPlant


def clock_due_after_data(step_at: float, data_out_at: float, clock_delay_s: float) -> tuple[float, bool]:
    """Wall time (s) to publish an instant's ``/clock``, and whether it was held back for its data.

    On the wall schedule, ``step_at + clock_delay_s``, not after the step's work: how long the
    publishing took must not move the instant every sim-time timer of the graph fires at. But never
    less than half the delay after the data went out (``data_out_at``; a step that started late), so
    the telemetry and the frame of ``t_k`` still reach the nodes before ``/clock = t_k``.
    """
    due = step_at + clock_delay_s
    earliest = data_out_at + 0.5 * clock_delay_s
    return (earliest, True) if earliest > due + 1e-9 else (due, False)  # 1 ns: rounding is not lateness


class SimVehicle:
    """The plant as the MAVLink server's :class:`~spiral_avoid.mavlink.sitl.VehicleLike`.

    ``landed`` is always False: the plant has no ground and spawns in the air.

    ``apply_setpoint`` only stores the command; :meth:`step` flies it for one control period (thrust,
    yaw rate, and the setpoint's roll and pitch in place of the plant's velocity loop), or,
    when the autopilot has no active setpoint, the vehicle's own controller: the project's regular
    control (:class:`~spiral_avoid.core.supervisor.RegularController`: altitude and heading hold),
    restarted (current altitude and heading) whenever it takes over from an offboard setpoint.
    """

    def __init__(self, plant: QuadrotorPlant, hold: SupervisorConfig) -> None:
        self.plant = plant
        self.regular = RegularController(hold)
        self.command: tuple[float, float] | None = None
        self.attitude: tuple[float, float] | None = None
        """``(roll, pitch)`` rad of the offboard setpoint (the bridge's velocity hold), None: the plant's."""
        self._offboard = False
        self.body_rates = (0.0, 0.0, 0.0)
        self.offboard_steps = 0
        self.own_steps = 0
        self.landed = False

    def telemetry(self) -> tuple[float, ...]:
        p = self.plant
        s = p.state
        pos, vel = s.position, s.velocity
        return (
            s.roll,
            s.pitch,
            s.yaw,
            *self.body_rates,
            float(pos[0]),
            float(pos[1]),
            float(pos[2]),
            float(vel[0]),
            float(vel[1]),
            float(vel[2]),
        )

    def apply_setpoint(
        self, thrust_n: float | None, yaw_rate: float | None, attitude: tuple[float, float] | None = None
    ) -> None:
        self.command = None if thrust_n is None or yaw_rate is None else (float(thrust_n), float(yaw_rate))
        self.attitude = None if self.command is None or attitude is None else (float(attitude[0]), float(attitude[1]))

    def step(self, dt: float) -> tuple[float, float]:
        """Fly one control period; returns the command flown (N, rad/s)."""
        p = self.plant
        before = p.state
        if self.command is not None:
            cmd = self.command
            self._offboard = True
            self.offboard_steps += 1
        else:
            if self._offboard:
                self.regular.reset(None)
                p.resume_velocity_loop()  # the autopilot's own velocity hold takes over without a bump
                self._offboard = False
            cmd = self.regular.command(p.vertical_speed, before.yaw, dt)
            self.own_steps += 1
        p.step(cmd[0], cmd[1], dt, self.attitude if self.command is not None else None)
        after = p.state
        # Body (FRD) rates from the Euler-angle rates over the step (ZYX kinematics).
        phi, theta = after.roll, after.pitch
        phi_dot = (after.roll - before.roll) / dt
        theta_dot = (after.pitch - before.pitch) / dt
        psi_dot = after.yaw_rate
        self.body_rates = (
            phi_dot - psi_dot * math.sin(theta),
            theta_dot * math.cos(phi) + psi_dot * math.sin(phi) * math.cos(theta),
            -theta_dot * math.sin(phi) + psi_dot * math.cos(phi) * math.cos(theta),
        )
        return cmd
