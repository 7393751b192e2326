"""One driver interface for every bus: connect, enable, command, read, disable, close.

Everything crossing this interface is in *joint space* (rad, rad/s, N·m at the joint as the rig
file defines it); each driver converts to its motors' units.  Drivers raise
:class:`DriverError` (naming motor, register and try count) and never swallow a failure: the
:class:`~physhmr.drivers.controller.RigController` turns every error into a fault and a safe
state.  Times are ``time.monotonic()`` seconds.
"""

from __future__ import annotations

import enum
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

from .rig import JointConfig, RigConfig


class DriverError(RuntimeError):
    """A bus or motor failed; ``motors`` names the joints involved (may be empty for the bus)."""

    def __init__(self, message: str, motors: tuple[str, ...] = (), *, bus_lost: bool = False):
        super().__init__(message)
        self.motors = tuple(motors)
        self.bus_lost = bus_lost


class Mode(enum.Enum):
    """What the motors are asked to do this cycle."""

    POSITION = "position"  # track position (with kp/kd/feed-forward where the motor has them)
    DAMPING = "damping"  # kp = 0, kd = damping: the joint resists motion but holds nothing
    TORQUE_OFF = "torque_off"  # no torque at all


@dataclass
class MotorCommand:
    """One cycle's command, joint space, arrays of length n_joints."""

    mode: Mode
    position: np.ndarray
    velocity: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    torque: np.ndarray

    @classmethod
    def zeros(cls, n: int, mode: Mode = Mode.TORQUE_OFF) -> "MotorCommand":
        z = np.zeros(n)
        return cls(mode, z.copy(), z.copy(), z.copy(), z.copy(), z.copy())


@dataclass
class Feedback:
    """Latest known state per motor.

    ``stamp[i]`` is the monotonic time of motor i's last *fresh* reply (``-inf`` if never);
    the values beside it are that reply's, so a caller always knows how old they are.
    ``error[i]`` is the motor's own fault word (Dynamixel Hardware Error Status bits, or the
    MIT state nibble when it is a fault), 0 when healthy.
    """

    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray
    stamp: np.ndarray
    error: np.ndarray
    error_text: list[str] = field(default_factory=list)

    @classmethod
    def empty(cls, n: int) -> "Feedback":
        return cls(np.zeros(n), np.zeros(n), np.zeros(n), np.full(n, -np.inf), np.zeros(n, dtype=np.int64),
                   [""] * n)

    def copy(self) -> "Feedback":
        return Feedback(self.position.copy(), self.velocity.copy(), self.effort.copy(), self.stamp.copy(),
                        self.error.copy(), list(self.error_text))

    def age(self, now: float) -> np.ndarray:
        return now - self.stamp


class Driver(ABC):
    """A bus of motors.  Not thread-safe: one control thread owns it (the RigController's)."""

    def __init__(self, rig: RigConfig):
        self.rig = rig
        self.joints: tuple[JointConfig, ...] = rig.joints
        self.n = len(rig.joints)

    @abstractmethod
    def connect(self) -> None:
        """Open the bus, find every motor (one error listing all missing ones), check models."""

    @abstractmethod
    def enable(self) -> None:
        """Configure (operating mode, gains, the motors' own watchdog) and switch torque on."""

    @abstractmethod
    def command(self, cmd: MotorCommand) -> None:
        """Send one cycle's command to every motor."""

    @abstractmethod
    def read(self) -> Feedback:
        """Refresh and return feedback; motors that did not answer keep their old stamp."""

    @abstractmethod
    def disable(self, mode: Mode) -> None:
        """Put every motor into ``mode`` (DAMPING or TORQUE_OFF), best effort, never raising."""

    @abstractmethod
    def close(self) -> None:
        """Safe state (torque off / damping, then disable) and release the bus; never raises."""

    def reconnect(self) -> bool:
        """Try to reopen a lost bus; True when every motor answers again."""
        try:
            self.close()
            self.connect()
            return True
        except DriverError:
            return False
