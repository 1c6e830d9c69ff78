"""The ``Vehicle`` interface: where messages come from and where commands go.

A vehicle is a source of timestamped messages (``SonarFrame``, ``Odometry``, ``TiltAngle``,
``VehicleEvent``) in one clock, and a sink for ``ThrustCommand`` and ``TiltCommand``. The PyBullet
simulator implements it; so do recordings (commands go nowhere) and live sensors. Everything
downstream (the Autonomy, the console, the runner) sees only this interface.
"""

from __future__ import annotations

import abc

from core.types import SonarSpec, ThrustCommand, TiltCommand, VehicleOutput

__all__ = ["Vehicle"]


class Vehicle(abc.ABC):
    """A source of messages in time order that accepts thrust and tilt commands."""

    @property
    @abc.abstractmethod
    def time_s(self) -> float:
        """The source's current time in its own clock [s]."""

    @property
    @abc.abstractmethod
    def sonar_spec(self) -> SonarSpec:
        """The geometry of the frames this vehicle's sonar produces."""

    @abc.abstractmethod
    def step(self, dt_s: float) -> list[VehicleOutput]:
        """Advance the source by ``dt_s`` seconds and return the messages stamped in
        (time_s, time_s + dt_s], oldest first: sensor messages, and from a recording played with
        its controls also its ``ConfigChange`` and ``Mission`` messages. A finished recording
        returns an empty list and sets :attr:`finished`."""

    @abc.abstractmethod
    def command_thrust(self, command: ThrustCommand) -> None:
        """Apply thruster forces from now on (a replay ignores them)."""

    @abc.abstractmethod
    def command_tilt(self, command: TiltCommand) -> None:
        """Change what the pan-tilt head does from now on."""

    @property
    def finished(self) -> bool:
        """True once a finite source (a recording) has nothing more to give."""
        return False

    def close(self) -> None:  # noqa: B027 - optional: a source that holds nothing keeps this no-op
        """Release what the source holds (a physics client, a file, a socket)."""

    def __enter__(self) -> Vehicle:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
